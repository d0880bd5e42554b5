"""Run a command that cannot outlive the process that started it.

    python services/runtime/tether.py CMD [ARG...]     # stdin: a pipe whose write end the parent keeps

The command runs in a session of its own. When this process's stdin reaches end-of-file
(the parent closed the pipe to ask for a stop, or died: the kernel closes a dead
process's files, after SIGKILL too), the command's whole process group gets SIGTERM,
then SIGKILL after ``GRACE_S``. Unlike a parent-death signal (Linux's
``prctl(PR_SET_PDEATHSIG)``, which reaches one process) this also ends the command's own
children: ``mlflow server`` serves from a uvicorn child of its own, which a killed
``mlflow server`` would leave behind, holding the port.

Exit status: the command's (128 + N for a signal N), or 0 after a stop this asked for.
Standard library only, so it runs as a plain script from any interpreter and directory.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

GRACE_S = 10.0


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: tether.py CMD [ARG...]", file=sys.stderr)
        return 2
    # The stop is ours to make; a stray SIGTERM or SIGINT to this process must not leave
    # the command untethered. Handlers (not SIG_IGN) so the command starts with defaults.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: None)
    child = subprocess.Popen(argv, stdin=subprocess.DEVNULL, start_new_session=True)
    fd = sys.stdin.fileno()
    while True:
        if child.poll() is not None:
            _end_group(child.pid, 0.0)  # whatever it left running in its group
            code = child.returncode
            return code if code >= 0 else 128 - code
        try:
            readable, _, _ = select.select([fd], [], [], 0.5)
            if readable and not os.read(fd, 4096):
                break
        except InterruptedError:
            continue
    _end_group(child.pid, GRACE_S, child)
    return 0


def _end_group(pgid: int, grace_s: float, child: subprocess.Popen | None = None) -> None:
    """SIGTERM to process group ``pgid``, SIGKILL to what is left after ``grace_s``
    (at once when ``grace_s`` is 0: the group's leader is gone)."""
    if grace_s > 0:
        try:
            os.killpg(pgid, signal.SIGTERM)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.1)
        # Its children get the rest of the grace too: the leader may exit before them.
        while time.monotonic() < deadline and _alive(pgid):
            time.sleep(0.1)
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    if child is not None:
        child.wait()


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
