"""Every meta-step's own metrics, beside the windowed rows MLflow shows.

MLflow gets one row per ``log_every`` window (means, so a 0/1 series becomes a fraction).
The per-step values go to ``<checkpoint dir>/artifacts/series/raw_metrics.jsonl.gz``, one
JSON object per step (``{"step": s, "metrics": {...}}``), uploaded with each checkpoint as
the run's ``series/raw_metrics.jsonl.gz`` artifact. A resumed run first drops the rows
after the step it resumes from, since it computes those steps again.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import shutil
from pathlib import Path

NAME = "raw_metrics.jsonl.gz"


class RawSeries:
    def __init__(self, directory: str | Path, start_step: int):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / ("." + NAME)  # the growing file; uploads go through a copy
        self.upload_path = self.dir / NAME
        rows = read(self.path)
        if any(r["step"] > start_step for r in rows):
            tmp = self.path.with_name(self.path.name + ".tmp")
            with gzip.open(tmp, "wt") as f:
                for r in rows:
                    if r["step"] <= start_step:
                        f.write(json.dumps(r) + "\n")
            os.replace(tmp, self.path)

    def add(self, step: int, metrics: dict) -> None:
        finite = {k: float(v) for k, v in metrics.items() if _finite(v)}
        with gzip.open(self.path, "at") as f:  # one gzip member per step: a kill loses at most that step
            f.write(json.dumps({"step": int(step), "metrics": finite}) + "\n")

    def snapshot(self) -> Path | None:
        """A consistent copy to upload (the training thread is the only writer)."""
        if not self.path.exists():
            return None
        shutil.copyfile(self.path, self.upload_path)
        return self.upload_path


def read(path: str | Path) -> list[dict]:
    """The rows of a raw series file; a torn last member (a kill mid-write) is dropped."""
    rows = []
    try:
        with gzip.open(path, "rt") as f:
            for line in f:
                try:
                    rows.append(json.loads(line))
                except ValueError:
                    break
    except (OSError, EOFError):
        pass
    return rows


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False
