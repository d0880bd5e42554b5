"""Default locations, all absolute, under one groove home (``$GROOVE_HOME`` or ``~/.groove``).

Absolute because a job submitted with ``ray job submit --working-dir .`` runs in a
temporary copy of the directory: a relative ``./mlflow.db`` or ``./checkpoints`` there
would vanish with the copy, and the run and its checkpoints with it.

    <home>/mlflow.db                 the default MLflow tracking store (sqlite)
    <home>/mlartifacts/              its artifact store
    <home>/checkpoints/<run_id>/     one run's orbax checkpoints (and unsent metrics)
"""

from __future__ import annotations

import os
from pathlib import Path


def groove_home() -> Path:
    return Path(os.environ.get("GROOVE_HOME") or "~/.groove").expanduser().resolve()


def default_tracking_uri() -> str:
    """``$MLFLOW_TRACKING_URI`` when set, else the home's sqlite store
    (``sqlite:////abs/path/mlflow.db``: four slashes, an absolute path)."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return sqlite_uri(groove_home() / "mlflow.db")


def sqlite_uri(path: str | Path) -> str:
    return "sqlite:///" + str(Path(path).expanduser().resolve())


def artifact_root() -> Path:
    return groove_home() / "mlartifacts"


def checkpoint_root() -> Path:
    return groove_home() / "checkpoints"


def run_checkpoint_dir(run_id: str) -> Path:
    return checkpoint_root() / run_id


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, or None for any other store."""
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri[len("sqlite:///"):])
