"""The MLflow store a run is tracked in: connecting (with errors in one line), the
experiment, the run's creation and reopening, and the source tags the UI shows.

`services.tracking` re-exports these; the `Tracker` there streams a run's rows.
"""

from __future__ import annotations

import getpass
import logging
import os
import re
import socket
import subprocess
import urllib.parse
from pathlib import Path

from mlflow import MlflowClient
from mlflow.entities import Param, RunTag

from services.runtime import paths
from services.runtime.errors import RuntimeFailure, one_line

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
# Fail fast against a dead server: the loop's thread retries on its own schedule.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
# A tracking server makes set_terminated print "View run … at: URL" lines; groove says where the run is itself.
os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
# ... and draws progress bars for every artifact download; groove's own lines say what happens.
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

MAX_BATCH = 1000  # MLflow's log_batch limit on metrics per call
MAX_PARAMS = 100  # ... and on params per call
MAX_TAG = 8000  # ... and on the length of a tag value


def _git(here: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_commit(start: Path | None = None) -> str | None:
    """The commit of the checkout holding this code (or ``start``), if there is one."""
    return _git(start or Path(__file__).resolve().parent, "rev-parse", "HEAD") or None


def git_state(start: Path | None = None) -> dict[str, str]:
    """The checkout's ``commit``, ``branch`` (absent when detached) and ``dirty`` ("true"
    when tracked files differ from the commit: the run's code is not the commit's), as far
    as there is a checkout; a job submitted without .git may pass its commit as
    ``$GROOVE_GIT_COMMIT`` (docs/cluster.md)."""
    here = start or Path(__file__).resolve().parent
    commit = git_commit(here)
    if commit is None:
        env = os.environ.get("GROOVE_GIT_COMMIT")
        return {"commit": env} if env else {}
    out = {"commit": commit}
    branch = _git(here, "rev-parse", "--abbrev-ref", "HEAD")
    if branch and branch != "HEAD":
        out["branch"] = branch
    status = _git(here, "status", "--porcelain", "--untracked-files=no")
    if status is not None:
        out["dirty"] = "true" if status else "false"
    return out


def connect(uri: str):
    """An `MlflowClient` for ``uri`` that has answered once; RuntimeFailure otherwise, in one
    whole line that names the URI and the cause."""
    # The sqlite store logs its table creation at INFO; keep the CLI's stderr for us.
    logging.getLogger("mlflow").setLevel(logging.WARNING)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    db = paths.sqlite_path(uri)
    if db is not None and not db.parent.is_dir():
        raise RuntimeFailure(f"MLflow tracking URI {uri}: directory {db.parent} does not exist")
    _check_listening(uri)
    # A sqlite store created here gets its `Default` experiment at creation, with the
    # artifact root the store is opened with: the working directory's ./mlruns unless
    # told otherwise. Point it beside the database (an existing store keeps its own).
    fresh = db is not None and not db.exists()
    saved = os.environ.get(_ARTIFACT_ROOT_ENV)
    if fresh:
        os.environ[_ARTIFACT_ROOT_ENV] = (db.parent / "mlartifacts").as_uri()
    try:
        client = MlflowClient(tracking_uri=uri)
        client.search_experiments(max_results=1)
    except Exception as e:  # mlflow raises many kinds: connection, store, URI errors
        if _refused_credentials(e):
            who = "the credentials in MLFLOW_TRACKING_USERNAME/PASSWORD" if os.environ.get(
                "MLFLOW_TRACKING_USERNAME") else "a request without credentials"
            raise RuntimeFailure(f"MLflow tracking URI {uri} refused {who} (HTTP {_refused_credentials(e)}); "
                                 "set MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD") from None
        raise RuntimeFailure(f"MLflow tracking URI {uri} unreachable: {one_line(e)}") from None
    finally:
        if fresh:
            if saved is None:
                os.environ.pop(_ARTIFACT_ROOT_ENV, None)
            else:
                os.environ[_ARTIFACT_ROOT_ENV] = saved
    return client


# What MLflow 3.18 opens a sqlite store with when no artifact root is given
# (`mlflow.tracking._tracking_service.utils._get_sqlalchemy_store`).
_ARTIFACT_ROOT_ENV = "_MLFLOW_SERVER_ARTIFACT_ROOT"


def _refused_credentials(e: Exception) -> int | None:
    """401 or 403 when a server with authentication (MLflow's basic-auth app, or a proxy in
    front) refused the request, else None. MLflow's REST client reports the status only in
    its message: "... failed with error code 401 != 200"."""
    match = re.search(r"error code (40[13])\b", str(e))
    return int(match.group(1)) if match else None


def _check_listening(uri: str, timeout: float = 5.0) -> None:
    """For a server URI, a TCP connect first: its error says what is wrong in a few words,
    where MLflow's own is a wrapped, several-hundred-character retry report."""
    parsed = urllib.parse.urlsplit(uri)
    if parsed.scheme not in ("http", "https") or not parsed.hostname:
        return
    try:
        port = parsed.port or (443 if parsed.scheme == "https" else 80)
    except ValueError:
        raise RuntimeFailure(f"MLflow tracking URI {uri}: bad port") from None
    try:
        with socket.create_connection((parsed.hostname, port), timeout=timeout):
            pass
    except OSError as e:
        cause = e.strerror or type(e).__name__
        raise RuntimeFailure(f"MLflow tracking URI {uri} unreachable: {cause.lower()} ({parsed.hostname}:{port})") from None


# MLflow 3's UI opens an experiment in its GenAI view (traces, judges, prompts) unless the
# experiment says it holds model development; groove's experiments are training runs.
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}


def experiment_id(client, name: str, artifact_location: str | None = None) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        if exp.lifecycle_stage == "deleted":
            raise RuntimeFailure(f"MLflow experiment {name!r} is deleted; restore it or pick another --experiment")
        if "mlflow.experimentKind" not in exp.tags:
            for k, v in EXPERIMENT_KIND.items():
                client.set_experiment_tag(exp.experiment_id, k, v)
        return exp.experiment_id
    return client.create_experiment(name, artifact_location=artifact_location, tags=EXPERIMENT_KIND)


def source_tags(git: dict[str, str], entry: str = "groove train") -> dict[str, str]:
    """What the UI's "Source" shows: the entry point, the kind of run, the user, and the
    checkout (`git_state`: commit, branch, and whether it had uncommitted changes)."""
    # RAY_JOB_CONFIG_JSON_ENV_VAR is set in a `ray job submit` driver.
    kind = "JOB" if os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR") else "LOCAL"
    tags = {"mlflow.source.name": entry, "mlflow.source.type": kind}
    try:
        tags["mlflow.user"] = getpass.getuser()
    except Exception:  # no user name in a bare container
        pass
    if git.get("commit"):
        tags["mlflow.source.git.commit"] = git["commit"]
    if git.get("branch"):
        tags["mlflow.source.git.branch"] = git["branch"]
    if git.get("dirty"):
        tags["groove.git_dirty"] = git["dirty"]
    return tags


def start_run(
    client,
    experiment: str,
    run_name: str,
    tags: dict[str, str],
    params: dict[str, str],
    artifact_location: str | None = None,
) -> str:
    """Create the job's run with its tags and params (all at once, before training)."""
    return create_run(client, experiment_id(client, experiment, artifact_location), run_name, tags, params)


def create_run(client, exp_id: str, run_name: str, tags: dict[str, str], params: dict) -> str:
    """A run in experiment ``exp_id`` with its tags and params, in MLflow's batch sizes."""
    run = client.create_run(exp_id, tags=tags, run_name=run_name)
    items = [Param(k, str(v)) for k, v in params.items()]
    for i in range(0, len(items), MAX_PARAMS):
        client.log_batch(run.info.run_id, params=items[i : i + MAX_PARAMS])
    client.log_batch(run.info.run_id, tags=[RunTag(k, v) for k, v in tags.items()])
    return run.info.run_id


def reopen_run(client, run_id: str) -> dict[str, set[int]]:
    """Mark an existing run RUNNING again (``--resume``) and return the steps of each metric
    it already holds (a `Tracker`'s ``logged``); RuntimeFailure if it is not there."""
    try:
        run = client.get_run(run_id)
    except Exception as e:
        raise RuntimeFailure(f"MLflow run {run_id} not found in the tracking store: {one_line(e)}") from None
    client.update_run(run_id, status="RUNNING")
    return logged_steps(client, run_id, run.data.metrics)


def set_tag(client, run_id: str, key: str, value: str) -> str | None:
    """Set one tag of the run; the store's refusal in one line, None when it took it."""
    try:
        client.set_tag(run_id, key, value[:MAX_TAG])
    except Exception as e:
        return one_line(e, 200)
    return None


def logged_steps(client, run_id: str, keys) -> dict[str, set[int]]:
    return {k: {m.step for m in client.get_metric_history(run_id, k)} for k in keys}
