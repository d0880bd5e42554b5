"""A meta-test's MLflow run: its metrics and artifacts."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from mlflow.entities import Metric

from services import tracking
from services.metatest.baseline_cache import as_array
from services.runtime import paths

# -- MLflow -----------------------------------------------------------------------------------


def metric_name(env: str) -> str:
    """An environment's name as MLflow allows it in a metric key (no ``@``: a handcrafted
    level's layout ``dense@2`` logs as ``dense_layout2``)."""
    return env.replace("@", "_layout")


def mlflow_metrics(results: dict[str, dict]) -> list[tuple[str, float, int]]:
    """``(key, value, step)`` rows: aggregates with CI bounds, each environment's mean score,
    and each learning curve with the agent update as its step."""
    rows = []
    for suite, r in results.items():
        agg = r["aggregate"]
        for k in ("iqm", "mean", "median", "optimality_gap"):
            rows.append((f"{suite}/{k}", agg[k], 0))
            if agg.get(k + "_ci"):
                rows += [(f"{suite}/{k}_ci_low", agg[k + "_ci"][0], 0), (f"{suite}/{k}_ci_high", agg[k + "_ci"][1], 0)]
        if "fraction_below_75" in r:
            rows.append((f"{suite}/fraction_below_75", r["fraction_below_75"]["fraction"], 0))
        for name, e in r["envs"].items():
            norm = as_array(e["normalized"])
            rows.append((f"{suite}/score/{metric_name(name)}", float(np.mean(norm)), 0))
            for step, v in zip(e["curve_updates"], e["curve"]):
                rows.append((f"{suite}/curve/{metric_name(name)}", v, int(step)))
    return [(k, float(v), s) for k, v, s in rows if v is not None and math.isfinite(v)]


def start_mlflow_run(client, uri: str, *, parent_run_id: str | None, experiment: str, run_name: str,
                     params: dict, tags: dict) -> str:
    """A child run of ``parent_run_id`` (in its experiment) when that run exists, else a run
    of its own in ``experiment``."""
    tags = {**tracking.source_tags(tracking.git_state(), "groove metatest"), **tags}
    exp_id = None
    if parent_run_id:
        try:
            exp_id = client.get_run(parent_run_id).info.experiment_id
            tags["mlflow.parentRunId"] = parent_run_id
        except Exception:
            exp_id = None  # a checkpoint whose run is in another store: a run of its own
    if exp_id is None:
        # As `groove train` does: a sqlite store keeps artifacts next to its database.
        db = paths.sqlite_path(uri)
        location = (db.parent / "mlartifacts" / experiment).as_uri() if db is not None else None
        exp_id = tracking.experiment_id(client, experiment, location)
    return tracking.create_run(client, exp_id, run_name, tags, params)


def log_results(client, run_id: str, results: dict[str, dict], files: list[Path]) -> None:
    ts = int(time.time() * 1000)
    rows = [Metric(k, v, ts, s) for k, v, s in mlflow_metrics(results)]
    for i in range(0, len(rows), tracking.MAX_BATCH):
        client.log_batch(run_id, metrics=rows[i : i + tracking.MAX_BATCH])
    for f in files:
        client.log_artifact(run_id, str(f), "metatest")
