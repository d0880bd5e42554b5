"""MLflow tracking of a meta-training job: one run per job, metrics streamed off the loop.

`Tracker.log_metrics` only puts the row on a queue; a background thread batches rows
into `MlflowClient.log_batch` calls, so a meta-step never waits for the tracking store.
When the store is unreachable the thread keeps the rows in memory, appends them to the
run's spool (`services.spool`, in its checkpoint directory) and retries with backoff;
once everything is sent the spool is emptied. Rows may arrive late, never twice: rows
whose delivery is in doubt are checked against the store before they are resent.

At the end of a run the tracker waits a bounded time for a store that does not answer.
What it still could not send stays in the spool, with the run's final status, and the
next tracker of the run (a resumed job, or `groove sync`) sends it.

Artifacts (files or directories) go through the same queue and are retried likewise;
their local copies stay under the checkpoint directory.
"""

from __future__ import annotations

import math
import os
import queue
import re
import socket
import subprocess
import threading
import time
import urllib.parse
import warnings
from collections import deque
from pathlib import Path

from services.errors import RuntimeFailure
from services.spool import METRICS_NAME, Artifact, Owed, Spool

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
# Fail fast against a dead server: the loop's thread retries on its own schedule.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
# A tracking server makes set_terminated print "View run … at: URL" lines; groove says where the run is itself.
os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
# ... and draws progress bars for every artifact download; groove's own lines say what happens.
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

SPOOL_NAME = METRICS_NAME
WAIT_RETRY_S = 2.0  # how often a closing tracker knocks on a store that does not answer
MAX_BATCH = 1000  # MLflow's log_batch limit on metrics per call
MAX_PARAMS = 100  # ... and on params per call
MAX_TAG = 8000  # ... and on the length of a tag value


class TrackingWarning(UserWarning):
    """Metrics or artifacts could not be sent (they are kept locally)."""


def git_commit(start: Path | None = None) -> str | None:
    """The commit of the checkout holding this code (or ``start``), if there is one."""
    here = start or Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else None


def connect(uri: str):
    """An `MlflowClient` for ``uri`` that has answered once; RuntimeFailure otherwise, in one
    whole line that names the URI and the cause."""
    import logging

    from mlflow import MlflowClient

    # The sqlite store logs its table creation at INFO; keep the CLI's stderr for us.
    logging.getLogger("mlflow").setLevel(logging.WARNING)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    from services import paths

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
        raise RuntimeFailure(f"MLflow tracking URI {uri} unreachable: {_one_line(e)}") from None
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


def _one_line(e: BaseException, limit: int = 240) -> str:
    """The error as one line; a long one is cut at a word, and the cut is marked."""
    text = " ".join(str(e).split()) or type(e).__name__
    errno = re.search(r"\[Errno -?\d+\] [^'\")(]+", text)
    if errno and len(text) > limit:
        return errno.group(0).strip()
    if len(text) <= limit:
        return text
    return text[:limit].rsplit(" ", 1)[0] + " …"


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


def source_tags(commit: str | None) -> dict[str, str]:
    """What the UI's "Source" shows: the entry point, the kind of run, and the commit."""
    import getpass

    tags = {"mlflow.source.name": "groove train", "mlflow.source.type": "JOB" if os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR") else "LOCAL"}  # set in a `ray job submit` driver
    try:
        tags["mlflow.user"] = getpass.getuser()
    except Exception:  # no user name in a bare container
        pass
    if commit:
        tags["mlflow.source.git.commit"] = commit
    return tags


class Tracker:
    """Streams one run's metrics and artifacts from a background thread.

    ``client`` is an `MlflowClient` (or anything with its ``log_batch``,
    ``get_metric_history``, ``log_artifact``, ``log_artifacts`` and ``set_terminated``);
    only the thread uses it after construction, until `close`.

    Each (metric, step) reaches the store once. ``logged`` holds what the store already
    has, and the spool's rows are added to it (a resumed run redoes the steps after its
    last checkpoint: they are not logged again). A batch whose reply was lost may have landed, and so may the rows of a spool
    left by an earlier process: before such rows are sent again, the store is asked which
    of their steps it holds, and those are dropped.
    """

    def __init__(self, client, run_id: str, spool_dir: str | Path, retry_s: float = 1.0, max_retry_s: float = 30.0,
                 logged: dict[str, set[int]] | None = None):
        self.client = client
        self.run_id = run_id
        self.spool = Spool(spool_dir)
        self.spool.acquire()  # one tracker per run directory: a second would send the spool twice
        self._logged = logged or {}
        self._retry_s, self._max_retry_s = retry_s, max_retry_s
        self._queue: queue.Queue = queue.Queue()
        self._pending: deque = deque()  # Metric rows not yet accepted by the store, oldest first
        self._spooled = 0  # how many of the oldest pending rows are already in the spool file
        self._unsure = 0  # how many of the oldest pending rows may already be in the store
        self._artifacts: deque[Artifact] = deque(self.spool.load_artifacts())
        self._lock = threading.Lock()  # guards the counters read by other threads
        self._waiters: list[threading.Event] = []  # flush() calls waiting for "all sent"
        self.sent = 0
        self.failures = 0
        self.failing = False  # the last attempt to reach the store failed
        self.last_error: str | None = None
        rows = self.spool.load_rows()
        self._pending.extend(rows)
        for key, _, _, step in rows:  # a resumed run computes these steps again: they go once, from here
            self._logged.setdefault(key, set()).add(step)
        self._spooled = self._unsure = len(rows)
        self._thread = threading.Thread(target=self._loop, name="groove-tracking", daemon=True)
        self._thread.start()

    # -- the training thread's side ---------------------------------------------------

    def log_metrics(self, metrics: dict, step: int) -> None:
        """Queue one row of metrics at ``step``; non-finite values, and values the store
        already holds at this step, are left out."""
        ts = int(time.time() * 1000)
        step = int(step)
        row = [(k, float(v), ts, step) for k, v in metrics.items() if _finite(v) and step not in self._logged.get(k, ())]
        if row:
            self._queue.put(("metrics", row))

    def log_artifact(self, local: str | Path, artifact_path: str | None = None) -> None:
        """Queue a file or a directory (its contents) for upload under ``artifact_path``."""
        self._queue.put(("artifact", Artifact(str(local), artifact_path)))

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending) + self._queue.qsize()

    def flush(self, timeout: float = 30.0) -> bool:
        """Wait until everything queued so far is sent; False if that did not happen."""
        done = threading.Event()
        self._queue.put(("flush", done))
        return done.wait(timeout)

    def close(self, status: str | None = "FINISHED", timeout: float = 30.0, wait_s: float = 0.0, on_wait=None) -> Owed:
        """Send what is left, mark the run ``status`` (None: leave it), and return what the
        store is still owed (kept in the spool, with a warning; `groove sync` sends it later).

        ``timeout`` bounds the sending of a store that answers. A store that does not answer
        is waited for up to ``wait_s`` seconds more (after one ``on_wait(message)`` call
        saying so), retrying every few seconds."""
        deadline = time.monotonic() + max(timeout, wait_s)
        done = self.flush(min(timeout, 2.0))
        if not done and self.failing and wait_s > 0:
            if on_wait is not None:
                on_wait(f"MLflow unreachable ({self.last_error}); waiting up to {wait_s:g} s to send the run's last "
                        f"{self.pending} metric values" + (f" and its {status} status" if status else ""))
            self._max_retry_s = min(self._max_retry_s, WAIT_RETRY_S)
        if not done:
            self.flush(max(0.0, deadline - time.monotonic()))
        self._queue.put(("stop", None))
        self._thread.join(max(1.0, deadline - time.monotonic()))
        with self._lock:
            unsent = len(self._pending)
            self._spool_rest()
            self.spool.replace_artifacts(self._artifacts)
        told = status is None or self._terminate(status, deadline)
        self.spool.release()
        owed = Owed(unsent, len(self._artifacts), None if told else status)
        if owed:
            warnings.warn(
                f"MLflow unreachable ({self.last_error}): {owed.describe()} " + (
                    f"kept in {self.spool.dir}; `groove sync {self.run_id}` sends them" if self.spool.error is None
                    else f"lost: the spool in {self.spool.dir} could not be written ({self.spool.error})"),
                TrackingWarning,
                stacklevel=2,
            )
        return owed

    def _terminate(self, status: str, deadline: float) -> bool:
        while True:
            try:
                self.client.set_terminated(self.run_id, status)
                self.spool.status_sent()
                return True
            except Exception as e:
                self.last_error = _one_line(e)
                if time.monotonic() + WAIT_RETRY_S > deadline:
                    self.spool.owe_status(status)
                    return False
                time.sleep(WAIT_RETRY_S)

    # -- the thread -------------------------------------------------------------------

    def _loop(self) -> None:
        backoff = 0.0
        next_try = 0.0
        stop = False
        while not stop:
            wait = max(0.05, next_try - time.monotonic()) if (self._pending or self._artifacts) else 0.5
            try:
                items = [self._queue.get(timeout=wait)]
            except queue.Empty:
                items = []
            while True:  # drain whatever else is there: one batch per wake-up
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            force = False
            for kind, payload in items:
                if kind == "metrics":
                    with self._lock:
                        self._pending.extend(payload)
                elif kind == "artifact":
                    self._artifacts.append(payload)
                elif kind == "flush":
                    self._waiters.append(payload)
                    force = True
                elif kind == "stop":
                    stop = force = True
            if (self._pending or self._artifacts) and (force or time.monotonic() >= next_try):
                if self._send():
                    backoff, next_try = 0.0, 0.0
                else:
                    backoff = min(self._max_retry_s, max(self._retry_s, 2 * backoff))
                    next_try = time.monotonic() + backoff
            if not self._pending and not self._artifacts:
                for ev in self._waiters:
                    ev.set()
                self._waiters.clear()

    def _send(self) -> bool:
        """Try to send everything pending; False (and spool the rest) on the first failure."""
        from mlflow.entities import Metric

        try:
            if self._unsure:
                self._drop_landed()
            while self._pending:
                with self._lock:
                    batch = [self._pending[i] for i in range(min(MAX_BATCH, len(self._pending)))]
                try:
                    self.client.log_batch(self.run_id, metrics=[Metric(k, v, ts, s) for k, v, ts, s in batch])
                except Exception:
                    self._unsure = max(self._unsure, len(batch))  # it may have landed all the same
                    raise
                with self._lock:
                    for _ in batch:
                        self._pending.popleft()
                    self.sent += len(batch)
                    self._unsure = max(0, self._unsure - len(batch))
                    if self._spooled:
                        self._spooled = max(0, self._spooled - len(batch))
                        self.spool.replace_rows(self._pending[i] for i in range(self._spooled))
            while self._artifacts:
                a = self._artifacts[0]
                if Path(a.local).is_dir():
                    self.client.log_artifacts(self.run_id, a.local, a.artifact_path)
                else:
                    self.client.log_artifact(self.run_id, a.local, a.artifact_path)
                self._artifacts.popleft()
            self.spool.replace_artifacts(())
            self.failing = False
            return True
        except Exception as e:  # connection refused, timeouts, server errors: retry later
            self.failures += 1
            self.failing = True
            self.last_error = _one_line(e)
            with self._lock:
                self._spool_rest()
                self.spool.replace_artifacts(self._artifacts)
            return False

    def _drop_landed(self) -> None:
        """Ask the store which of the unsure rows' steps it holds, and drop those rows."""
        with self._lock:
            unsure = [self._pending[i] for i in range(self._unsure)]
        held = {k: {m.step for m in self.client.get_metric_history(self.run_id, k)} for k in {r[0] for r in unsure}}
        with self._lock:
            keep = [r[3] not in held[r[0]] for r in unsure]
            spooled_unsure = min(self._spooled, len(unsure))
            rest = [self._pending[i] for i in range(len(unsure), len(self._pending))]
            self._pending = deque([r for r, k in zip(unsure, keep) if k] + rest)
            self._spooled = sum(keep[:spooled_unsure]) + max(0, self._spooled - len(unsure))
            self._unsure = 0
            self.spool.replace_rows(self._pending[i] for i in range(self._spooled))

    # -- the spool file (called with the lock held) ----------------------------------

    def _spool_rest(self) -> None:
        if self._spooled >= len(self._pending):
            return
        self.spool.append_rows(self._pending[i] for i in range(self._spooled, len(self._pending)))
        self._spooled = len(self._pending)


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def start_run(
    client,
    experiment: str,
    run_name: str,
    tags: dict[str, str],
    params: dict[str, str],
    artifact_location: str | None = None,
) -> str:
    """Create the job's run with its tags and params (all at once, before training)."""
    from mlflow.entities import Param, RunTag

    exp_id = experiment_id(client, experiment, artifact_location)
    run = client.create_run(exp_id, tags=tags, run_name=run_name)
    items = [Param(k, v) for k, v in params.items()]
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
        raise RuntimeFailure(f"MLflow run {run_id} not found in the tracking store: {_one_line(e)}") from None
    client.update_run(run_id, status="RUNNING")
    return logged_steps(client, run_id, run.data.metrics)


def set_tag(client, run_id: str, key: str, value: str) -> str | None:
    """Set one tag of the run; the store's refusal in one line, None when it took it."""
    try:
        client.set_tag(run_id, key, value[:MAX_TAG])
    except Exception as e:
        return _one_line(e, 200)
    return None


def logged_steps(client, run_id: str, keys) -> dict[str, set[int]]:
    return {k: {m.step for m in client.get_metric_history(run_id, k)} for k in keys}
