"""Which checkpoints a run keeps: the latest few, plus the best on the validation set.

A periodic meta-test scores a checkpoint's η on the *validation* levels some time after
the checkpoint was written (it runs as Ray tasks beside training). Orbax 0.12.8's
`BestN` policy ranks checkpoints by metrics given at save time, which we do not have
then, so the rule is our own preservation policy beside orbax's `LatestN`:

  keep = latest ``max_to_keep``  ∪  {best validated step}  ∪  {steps whose score is pending}

The scores live in ``<checkpoint dir>/validation.json`` (written atomically), so the best
survives a restart and `groove metatest --which best` can read it. Orbax applies the
policy when it saves, so a checkpoint that stops being kept goes at the next save.
Without any score (the meta-test off), the best is the latest.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

VALIDATION_FILE = "validation.json"


class KeepSteps(pp.PreservationPolicy):
    """Preserves the checkpoints whose steps are in ``steps``, a set the caller updates."""

    def __init__(self):
        self.steps: set[int] = set()

    def should_preserve(self, checkpoints, *, context):
        return [c.step in self.steps for c in checkpoints]


class Validation:
    """The validation scores of one run's checkpoints, and the steps awaiting one."""

    def __init__(self, directory: Path):
        self.path = Path(directory) / VALIDATION_FILE
        self.scores: dict[int, float] = {}
        self.cis: dict[int, list[float]] = {}  # each score's 95 % CI, where it came with one
        self.pending: set[int] = set()
        self.keep = KeepSteps()
        if self.path.exists():
            data = json.loads(self.path.read_text())
            self.scores = {int(k): float(v) for k, v in data.get("scores", {}).items()}
            self.pending = {int(s) for s in data.get("pending", [])}
            self.cis = {int(k): [float(x) for x in v] for k, v in data.get("cis", {}).items()}
        self._update_keep()

    def policy(self, max_to_keep: int) -> pp.PreservationPolicy:
        return pp.AnyPreservationPolicy([pp.LatestN(max_to_keep), self.keep])

    def best_step(self) -> int | None:
        """The step with the highest finite score (the earliest among ties); None if none."""
        finite = [(s, v) for s, v in self.scores.items() if math.isfinite(v)]
        return max(finite, key=lambda sv: (sv[1], -sv[0]))[0] if finite else None

    def expect(self, step: int) -> None:
        """A score for ``step`` is on its way: keep its checkpoint until it arrives."""
        self.pending.add(int(step))
        self._write()

    def record(self, step: int, score: float, ci=None) -> bool:
        """``step`` scored ``score`` (with its CI ``[low, high]``); returns whether it is now the best."""
        self.scores[int(step)] = float(score)
        if ci is not None:
            self.cis[int(step)] = [float(ci[0]), float(ci[1])]
        self.pending.discard(int(step))
        self._write()
        return self.best_step() == int(step)

    def forget_pending(self) -> None:
        """A new process: scores still pending from the last one will not arrive."""
        if self.pending:
            self.pending.clear()
            self._write()

    def _update_keep(self) -> None:
        best = self.best_step()
        self.keep.steps = set(self.pending) | ({best} if best is not None else set())

    def _write(self) -> None:
        self._update_keep()
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"scores": {str(k): v for k, v in sorted(self.scores.items())},
                                   "cis": {str(k): v for k, v in sorted(self.cis.items())},
                                   "pending": sorted(self.pending), "best": self.best_step()}))
        os.replace(tmp, self.path)
