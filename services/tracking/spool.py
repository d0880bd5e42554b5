"""What a run owes its tracking store, kept on disk in the run's checkpoint directory.

While the store is unreachable a `Tracker` keeps here what it could not send, so that
neither a crash nor an outage that outlasts the run loses any of it:

    unsent_metrics.jsonl    metric rows, one JSON object per line (oldest first)
    unsent_artifacts.jsonl  files or directories still to upload, and where to
    unsent_status.json      the status the run ended with, when the store never heard it
    unregistered_eta.json   the registered model its η was not registered under (the store was away)
    tracking.json           the run id and the tracking URI, so `groove sync` needs neither
    .tracker.lock           held (flock) by the one live tracker of the run

Every write replaces a file atomically or appends and fsyncs, so a kill mid-write leaves
at worst one torn last line, which the loader skips. A write that fails (a full disk, the
one a local store is on too) is not raised but remembered in ``Spool.error``: the tracker
keeps what it owes in memory and goes on retrying the store, and says at the end what
could not be kept.
"""

from __future__ import annotations

import fcntl
import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

from services.runtime.errors import RuntimeFailure

METRICS_NAME = "unsent_metrics.jsonl"
ARTIFACTS_NAME = "unsent_artifacts.jsonl"
STATUS_NAME = "unsent_status.json"
REGISTRY_NAME = "unregistered_eta.json"
RECORD_NAME = "tracking.json"

Row = tuple  # (key, value, timestamp_ms, step)


@dataclass(frozen=True)
class Artifact:
    local: str
    artifact_path: str | None


@dataclass(frozen=True)
class Owed:
    """What a run still owes its store after a tracker closed: nothing when all are 0/None."""

    metrics: int = 0
    artifacts: int = 0
    status: str | None = None  # the final status the store has not been told

    def __bool__(self) -> bool:
        return bool(self.metrics or self.artifacts or self.status)

    def describe(self) -> str:
        parts = []
        if self.metrics:
            parts.append(f"{self.metrics} metric values")
        if self.artifacts:
            parts.append(f"{self.artifacts} artifacts")
        if self.status:
            parts.append(f"the {self.status} status")
        if len(parts) < 2:
            return parts[0] if parts else "nothing"
        return ", ".join(parts[:-1]) + " and " + parts[-1]


def _tolerant(write):
    @functools.wraps(write)
    def wrapper(self, *args):
        try:
            write(self, *args)
        except OSError as e:
            self.error = e.strerror or str(e)

    return wrapper


class Spool:
    """The owed files of one run directory."""

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.metrics = self.dir / METRICS_NAME
        self.artifacts = self.dir / ARTIFACTS_NAME
        self.status = self.dir / STATUS_NAME
        self.record = self.dir / RECORD_NAME
        self.registry = self.dir / REGISTRY_NAME
        self._lock_file = None
        self.error: str | None = None  # why the last write that failed did

    def acquire(self) -> None:
        """Take the run's tracker lock; RuntimeFailure when a live process holds it (the
        kernel drops the lock of a process that dies, so a crash never leaves it stuck)."""
        f = open(self.dir / ".tracker.lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise RuntimeFailure(f"another live process is tracking the run in {self.dir}; wait for it to end") from None
        self._lock_file = f

    def release(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()  # closing the descriptor releases the flock
            self._lock_file = None

    def owes(self) -> bool:
        return any(p.exists() for p in (self.metrics, self.artifacts, self.status, self.registry))

    # -- metric rows ------------------------------------------------------------------

    @_tolerant
    def append_rows(self, rows) -> None:
        with open(self.metrics, "a") as f:
            f.write("".join(map(_row_line, rows)))
            f.flush()
            os.fsync(f.fileno())

    @_tolerant
    def replace_rows(self, rows) -> None:
        _replace_lines(self.metrics, map(_row_line, rows))

    def load_rows(self) -> list[Row]:
        rows = []
        for d in _jsonl(self.metrics):
            try:
                rows.append((d["key"], float(d["value"]), int(d["timestamp"]), int(d["step"])))
            except (KeyError, TypeError, ValueError):
                continue
        return rows

    # -- artifacts --------------------------------------------------------------------

    @_tolerant
    def replace_artifacts(self, artifacts) -> None:
        _replace_lines(self.artifacts, (json.dumps({"local": a.local, "artifact_path": a.artifact_path}) + "\n"
                                        for a in artifacts))

    def load_artifacts(self) -> list[Artifact]:
        """The owed uploads whose local copy is still there (a deleted one cannot be sent)."""
        out = []
        for d in _jsonl(self.artifacts):
            if isinstance(d, dict) and isinstance(d.get("local"), str) and Path(d["local"]).exists():
                out.append(Artifact(d["local"], d.get("artifact_path")))
        return out

    # -- the final status, the registration and the run record -----------------------

    @_tolerant
    def owe_status(self, status: str) -> None:
        _replace(self.status, json.dumps({"status": status}))

    def owed_status(self) -> str | None:
        return _field(self.status, "status")

    def status_sent(self) -> None:
        self.status.unlink(missing_ok=True)

    @_tolerant
    def owe_registration(self, name: str) -> None:
        _replace(self.registry, json.dumps({"name": name}))

    def owed_registration(self) -> str | None:
        return _field(self.registry, "name")

    def registered(self) -> None:
        self.registry.unlink(missing_ok=True)

    @_tolerant
    def write_record(self, run_id: str, tracking_uri: str) -> None:
        _replace(self.record, json.dumps({"run_id": run_id, "tracking_uri": tracking_uri}))

    def read_record(self) -> dict | None:
        try:
            d = json.loads(self.record.read_text())
        except (OSError, ValueError):
            return None
        return d if isinstance(d, dict) and "run_id" in d else None


def _row_line(row) -> str:
    k, v, ts, s = row
    return json.dumps({"key": k, "value": v, "timestamp": ts, "step": s}) + "\n"


def _field(path: Path, key: str):
    """``key`` of the one-object JSON file ``path``; None when it is absent or unreadable."""
    try:
        return json.loads(path.read_text())[key]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _replace_lines(path: Path, lines) -> None:
    """``path`` holds exactly ``lines``; no lines: no file (nothing is owed)."""
    text = "".join(lines)
    if text:
        _replace(path, text)
    else:
        path.unlink(missing_ok=True)


def _replace(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _jsonl(path: Path):
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return
    for line in lines:
        try:
            yield json.loads(line)
        except ValueError:
            continue  # a line torn by a crash mid-write
