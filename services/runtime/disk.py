"""A full checkpoint disk: recognised in whatever form it arrives, and said in one line.

Everything a run writes (checkpoints, the raw series, artifacts, the spool) lives in its
checkpoint directory, so when that filesystem fills, the first write to fail may be
orbax's — in its save thread, re-raised at the next save or wait, as an ``OSError`` or
as tensorstore's ``ValueError("RESOURCE_EXHAUSTED: ... No space left on device
[os_error_code='28']")`` — or one of ours. Whichever it is, `groove train` stops with
one line (docs/cluster.md, "When processes die", says why it stops rather than going
on). A save that failed leaves only orbax's ``<step>.orbax-checkpoint-tmp`` directory,
which is never listed as a checkpoint; the writer of the next run removes it.
"""

from __future__ import annotations

import errno
import logging
import shutil
import sys
from pathlib import Path

_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
# How tensorstore, orbax and sqlite word it when they pass the failure on as text.
_TEXTS = ("No space left on device", "Disk quota exceeded", "os_error_code='28'", "os_error_code='122'",
          "database or disk is full")


def is_full(error: BaseException | None) -> bool:
    """Whether ``error``, or anything in its cause/context chain, is a full disk."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, OSError) and error.errno in _ERRNOS:
            return True
        if any(t in str(error) for t in _TEXTS):
            return True
        error = error.__cause__ or error.__context__
    return False


def free_bytes(directory: Path) -> int | None:
    try:
        return shutil.disk_usage(directory).free
    except OSError:
        return None


def used_bytes(directory: Path) -> int:
    """What ``directory`` occupies on disk (allocated blocks, as ``du`` counts them)."""
    total = 0
    for p in directory.rglob("*"):
        try:
            total += p.lstat().st_blocks * 512
        except OSError:
            continue
    return total


def human(n: int | None) -> str:
    if n is None:
        return "an unknown amount"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def finished_steps(directory: Path) -> list[int]:
    """The steps of the complete checkpoints in ``directory``, oldest first: orbax renames
    a save's ``<step>.orbax-checkpoint-tmp`` to ``<step>`` only once it is whole. Read
    without orbax, since its manager may be the thing that just failed."""
    try:
        return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit() and p.is_dir())
    except OSError:
        return []


def failure_line(directory: Path, resume: str) -> str:
    """The one line a run stopped by a full disk ends with: where, how much is free, how
    much a checkpoint takes, the last good step, and how to go on."""
    steps = finished_steps(directory)
    free = f"checkpoint disk full: {directory} has {human(free_bytes(directory))} free"
    if not steps:
        return f"{free}; training stopped before its first checkpoint. Free space there, then start the run again"
    return (f"{free}, a checkpoint takes {human(used_bytes(directory / str(steps[-1])))}; training stopped, "
            f"the last good checkpoint is step {steps[-1]}. Free space there, then continue with: {resume}")


def quiet_orbax_when_full() -> None:
    """Keep what a save that failed on a full disk prints by itself off stderr, once per
    process: orbax's error log (absl's logger), asyncio's "exception was never retrieved"
    for the save's other writes, tensorstore's late callbacks (below), and a local sqlite
    MLflow store's error log when it is on the same disk."""
    # mlflow.store.db.utils logs each failed write of a sqlite store with its traceback;
    # the tracker retries it, and says at the end what was not sent.
    for name in ("absl", "asyncio", "mlflow.store.db.utils"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, QuietWhenFull) for f in logger.filters):
            logger.addFilter(QuietWhenFull())
    if not isinstance(sys.unraisablehook, _LateCallbacks):
        sys.unraisablehook = _LateCallbacks(sys.unraisablehook)


class _LateCallbacks:
    """When one write of an orbax save fails, orbax closes the event loop that awaited
    them all; tensorstore's callbacks for the writes still in flight then find it closed,
    and each prints ``RuntimeError: Event loop is closed`` as an unraisable exception
    (dozens per failed save). Those alone are dropped; anything else goes to the hook
    that was there before."""

    def __init__(self, previous):
        self.previous = previous

    def __call__(self, unraisable) -> None:
        e = unraisable.exc_value
        if isinstance(e, RuntimeError) and str(e) == "Event loop is closed" and unraisable.object is None:
            return
        self.previous(unraisable)


class QuietWhenFull(logging.Filter):
    """Drops a log record (with its traceback) of a write that failed on a full disk —
    orbax's save thread, asyncio's unretrieved task, sqlite's failed write: the failure
    reaches the caller, which says it in one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (is_full(exc) or any(t in record.getMessage() for t in _TEXTS))
