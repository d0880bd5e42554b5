"""Errors a user can cause, said in one line at the edge with the contract's exit codes."""

import os
import re
import traceback
from pathlib import Path


class UsageError(Exception):
    """Bad arguments or configuration, caught before any work starts: exit code 2."""

    exit_code = 2


class RuntimeFailure(Exception):
    """A failure while working (missing checkpoint, unreachable service): exit code 1."""

    exit_code = 1


def check_writable(flag: str, file: str) -> Path:
    """``file`` as a Path, or a UsageError naming ``flag`` when it could not be written:
    caught before any work is done, so a long run never ends in a failed write."""
    path = Path(file).expanduser()
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise UsageError(f"{flag} {file}: is a directory")
    if not parent.is_dir():
        raise UsageError(f"{flag} {file}: directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{flag} {file}: directory {str(parent)!r} is not writable")
    return path


def logged_failure(what: str, error: BaseException, log: Path) -> RuntimeFailure:
    """A one-line RuntimeFailure for an unexpected ``error`` while ``what`` ran, with the
    traceback being handled written to ``log`` (the line says where). Call it inside the
    ``except`` block and raise what it returns ``from None``."""
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(traceback.format_exc())
        where = f"traceback in {log}"
    except OSError as e:  # e.g. the disk that holds it is full: the line still goes out
        where = f"traceback not written to {log}: {e.strerror or e}"
    return RuntimeFailure(f"{what} failed: {' '.join(str(error).split())[:200]} ({where})")


def one_line(e: BaseException, limit: int = 240) -> str:
    """The error as one line; a long one is cut at a word, and the cut is marked."""
    text = " ".join(str(e).split()) or type(e).__name__
    errno = re.search(r"\[Errno -?\d+\] [^'\")(]+", text)
    if errno and len(text) > limit:
        return errno.group(0).strip()
    if len(text) <= limit:
        return text
    return text[:limit].rsplit(" ", 1)[0] + " …"
