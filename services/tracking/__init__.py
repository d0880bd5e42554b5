"""MLflow tracking of a meta-training job: one run per job, metrics streamed off the loop.

`Tracker.log_metrics` only puts the row on a queue; a background thread batches rows
into `MlflowClient.log_batch` calls, so a meta-step never waits for the tracking store.
When the store is unreachable the thread keeps the rows in memory, appends them to the
run's spool (`services.tracking.spool`, in its checkpoint directory) and retries with backoff;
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
import queue
import threading
import time
import warnings
from collections import deque
from pathlib import Path

from mlflow.entities import Metric

from services.tracking.spool import METRICS_NAME, Artifact, Owed, Spool

# The store's side (connect, experiments, runs), part of this package's API.
from services.tracking.store import (  # noqa: F401
    EXPERIMENT_KIND,
    MAX_BATCH,
    MAX_PARAMS,
    connect,
    create_run,
    experiment_id,
    git_commit,
    git_state,
    logged_steps,
    one_line,
    reopen_run,
    set_tag,
    source_tags,
    start_run,
)

SPOOL_NAME = METRICS_NAME
WAIT_RETRY_S = 2.0  # how often a closing tracker knocks on a store that does not answer


class TrackingWarning(UserWarning):
    """Metrics or artifacts could not be sent (they are kept locally)."""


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
                self.last_error = one_line(e)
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
            self.last_error = one_line(e)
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
