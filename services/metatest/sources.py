"""Where the η under test comes from: a training run's checkpoint or a portable file."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from groove_core.portable import load_eta, read_eta_file, untrained_eta
from services import checkpoints
from services.config import job as config

# -- where η comes from -------------------------------------------------------------------

# Curriculum score -> the method's name in reports (GROOVE is LPG with algorithmic regret).
METHOD_NAMES = {"algorithmic_regret": "groove", "uniform": "lpg"}


@dataclasses.dataclass
class Source:
    rule: Any  # LPGRule
    eta: Any
    method: str
    seed: int | None = None  # the meta-training seed (what `--untrained` draws η from)
    run_id: str | None = None
    tracking_uri: str | None = None
    experiment: str | None = None
    step: int | None = None
    checkpoint: str | None = None
    commit: str | None = None  # the commit that trained η, where the checkpoint recorded it

    def describe(self) -> dict:
        return {k: getattr(self, k) for k in ("method", "seed", "run_id", "step", "checkpoint")}

    def provenance(self) -> dict:
        """Where η came from, as an η file records it: the run, its experiment, the step and
        the commit; no path (a checkpoint folder or a store names one machine only)."""
        out = {k: getattr(self, k) for k in ("method", "seed", "run_id", "experiment", "step", "commit")}
        return {k: v for k, v in out.items() if v is not None}

    def untrained(self) -> "Source":
        """The η this run started from: the baseline every trained η is compared against."""
        if self.seed is None:
            raise ValueError("the source records no meta-training seed to draw an untrained η from")
        return dataclasses.replace(self, eta=untrained_eta(self.rule, self.seed), method="untrained", step=0)


def load_checkpoint(directory: str | Path, which: str | int = "latest") -> Source:
    """η (and the rule it drives) from a training run's checkpoint: ``"latest"`` (the
    newest intact one), ``"best"`` (the best on the run's validation set; the latest
    when none was validated) or a meta-step."""
    ckpt = checkpoints.Checkpointer(directory)
    meta = ckpt.latest_meta()
    job = config.from_dict(meta["config"])
    abstract = checkpoints.abstract_state(job)
    if which == "latest":
        restored = ckpt.restore(abstract)
    else:
        restored = ckpt.restore(abstract, step=ckpt.select(which))
    return Source(
        rule=job.lpg,
        eta=restored.state.eta,
        method=METHOD_NAMES.get(job.curriculum.score, job.curriculum.score),
        seed=job.seed,
        run_id=meta.get("run_id"),
        tracking_uri=meta.get("tracking_uri"),
        experiment=meta.get("experiment"),
        step=restored.step,
        checkpoint=str(Path(directory).resolve()),
        commit=meta.get("commit"),
    )


def load_eta_file(path: str | Path) -> Source:
    """η from a `groove export-eta` file."""
    rule, eta = load_eta(path)
    src = read_eta_file(path)[0].get("source", {})
    return Source(rule=rule, eta=eta, method=src.get("method") or "lpg", seed=src.get("seed"),
                  run_id=src.get("run_id"), tracking_uri=src.get("tracking_uri"),
                  experiment=src.get("experiment"), step=src.get("step"), checkpoint=str(Path(path).resolve()),
                  commit=src.get("commit"))
