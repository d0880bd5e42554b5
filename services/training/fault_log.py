"""What the Ray engine's fault recovery has done so far (`faults.Workers` keeps one): the
learners found dead, the counts a checkpoint carries to a resumed run, and the step's
``fault/*`` metrics."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class FaultLog:
    dead: set = dataclasses.field(default_factory=set)  # learners found dead, not yet replaced
    learners_replaced: int = 0
    learners_rejoined: int = 0  # replacements moved back onto a node that joined again
    buffer_restores: int = 0
    buffer_restored_from: int = -1  # the checkpoint step of the last restore (-1: none)
    lost_between: int = 0  # rows lost between steps (found by a snapshot), not yet reported
    # Scorers are started by the buffer actor, which owns them: a buffer that dies takes
    # the ones it started with it, and its successor counts from 0. This keeps the
    # replacements the lost buffers had made, so the run's count only grows.
    scorers_replaced_before: int = 0

    def counts(self, buffer_stats: dict) -> dict:
        """The run's fault counts so far, as a checkpoint keeps them for a resumed run."""
        return {"learners_replaced": self.learners_replaced, "learners_rejoined": self.learners_rejoined,
                "buffer_restores": self.buffer_restores,
                "scorers_replaced": self.scorers_replaced_before + buffer_stats.get("scorer/replaced", 0)}

    def load(self, counts: dict) -> None:
        """Go on from a checkpoint's `counts` (none in a checkpoint of a fresh or older run)."""
        self.learners_replaced = int(counts.get("learners_replaced", 0))
        self.learners_rejoined = int(counts.get("learners_rejoined", 0))
        self.buffer_restores = int(counts.get("buffer_restores", 0))
        self.scorers_replaced_before = int(counts.get("scorers_replaced", 0))

    def metrics(self, lost_rows: int, answered: int, buffer_stats: dict) -> dict:
        lost_rows, self.lost_between = lost_rows + self.lost_between, 0
        counts = self.counts(buffer_stats)
        out = {
            "scorer/replaced": counts["scorers_replaced"],
            "fault/learners_replaced": self.learners_replaced,
            "fault/learners_rejoined": self.learners_rejoined,
            "fault/buffer_restores": self.buffer_restores,
            "fault/lost_lifetimes": lost_rows,  # this step's, and those lost since the last
            "fault/learners_answered": answered,  # learners whose gradient this step averaged
        }
        if self.buffer_restored_from >= 0:
            out["fault/buffer_restored_from"] = self.buffer_restored_from
        return out
