"""Keep one Ray node running on a server, and say each loss in one line.

    python deploy/ray/supervise.py [--log FILE] [--backoff S] -- ray start --block --address HEAD:6379 ...

Runs the command (``ray start --block`` for a worker server), its output appended to
``--log`` rather than the console, and starts it again whenever it exits. This is the
supervisor that `docs/cluster.md` assumes on a server without the cluster launcher's
autoscaler (which restarts lost workers itself): a server whose link was down for longer
than the head's node timeout comes back to a head that has declared its node dead, its
raylet exits with a fatal C++ log line (and, in some Ray versions, a stack dump), and
``ray start --block`` ends.
Here that is one line on the console, naming the cause and where the dump is, and the node
starts again under a new node id; a run waiting for it (its learners held or crowded onto
the other servers) moves them back onto it between meta-steps (`faults.Workers.rejoin`).

A node that ends within ``--backoff`` seconds of its start (a wrong address, the head not
up yet) waits twice as long before the next try, up to 5 minutes. SIGTERM or SIGINT ends the
node (SIGTERM to its process group: ``ray start --block`` takes its own processes down) and
then this script, with status 0. It never runs ``ray stop``, which ends every Ray process on
the machine, other clusters' too.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

MAX_BACKOFF_S = 300.0
# Lines of a node's output that say why it ended, most telling first.
CAUSES = (
    re.compile(r"marked (as )?dead|has been marked dead|node .* is dead", re.IGNORECASE),
    re.compile(r"Check failed.*|exited unexpectedly.*", re.IGNORECASE),
    re.compile(r"raylet \[exit code=-?\d+\]|gcs_server \[exit code=-?\d+\]", re.IGNORECASE),
    re.compile(r"\b(error|fatal)\b.*", re.IGNORECASE),
)


ANSI = re.compile(r"\x1b\[[0-9;]*m")
# The prefixes of Ray's log lines: Python's ("2026-12-21 06:51:15,250\tERR scripts.py:1307 -- ")
# and glog's ("[2026-12-21 06:41:02,120 C 4121 4121] (raylet) ").
PREFIX = re.compile(r"^(\d{4}-\d\d-\d\d [\d:,.]+\s+\w+\s+\S+ -- |\[[^\]]*\]\s*(\([^)]*\)\s*)?)")


def cause(text: str) -> str:
    """The line of a node's output that best says why it ended (the first match of the
    most telling pattern, with the line after it when it ends in a colon), without colours
    or log prefixes, shortened; '' when none says."""
    lines = [_bare(ANSI.sub("", line)) for line in text.splitlines()]
    lines = [line for line in lines if line]
    for pattern in CAUSES:
        for n, line in enumerate(lines):
            if pattern.search(line):
                if line.endswith(":") and n + 1 < len(lines):
                    line = f"{line} {lines[n + 1]}"
                return line if len(line) <= 160 else line[:157] + "..."
    return ""


def _bare(line: str) -> str:
    """``line`` without its log prefixes: `ray start` echoes a raylet's glog line under a
    prefix of its own, so there may be two."""
    line = line.strip()
    while (bare := PREFIX.sub("", line, count=1).strip()) != line:
        line = bare
    return line


def say(message: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} supervise: {message}", flush=True)


class Supervisor:
    """Runs ``command`` again each time it ends, until SIGTERM or SIGINT."""

    def __init__(self, command: list[str], log: Path, backoff: float):
        self.command, self.log, self.backoff = command, log, backoff
        self.child: subprocess.Popen | None = None
        self.stopping = False

    def stop(self, _signum=None, _frame=None) -> None:
        self.stopping = True
        if self.child is not None and self.child.poll() is None:
            try:
                os.killpg(self.child.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    def run(self) -> int:
        before = {sig: signal.signal(sig, self.stop) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            self._loop()
        finally:  # in-process callers (the tests) get their own handlers back
            for sig, handler in before.items():
                signal.signal(sig, handler)
        return 0

    def _loop(self) -> None:
        wait = self.backoff
        while not self.stopping:
            offset = self.log.stat().st_size if self.log.exists() else 0
            with open(self.log, "ab") as out:
                self.child = subprocess.Popen(self.command, stdout=out, stderr=subprocess.STDOUT,
                                              start_new_session=True)
            if self.stopping:  # a signal came while it started
                self.stop()
            t0 = time.monotonic()
            say(f"started {Path(self.command[0]).name} (pid {self.child.pid}); its output goes to {self.log}")
            code = self.child.wait()
            lived = time.monotonic() - t0
            if self.stopping:
                say(f"stopped the node (status {code})")
                return
            with open(self.log, "rb") as f:
                f.seek(offset)
                why = cause(f.read().decode(errors="replace"))
            wait = self.backoff if lived > self.backoff else min(2 * wait, MAX_BACKOFF_S)
            say(f"the node ended (status {code}) after {lived:.0f} s" + (f": {why}" if why else "")
                + f"; details in {self.log}; starting it again in {wait:.0f} s")
            deadline = time.monotonic() + wait
            while not self.stopping and time.monotonic() < deadline:
                time.sleep(min(0.2, wait))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="supervise.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--log", type=Path, default=Path("ray-node.log"), help="where the node's output goes")
    parser.add_argument("--backoff", type=float, default=5.0, help="seconds before a restart (doubles in a crash loop)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then the node's command")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the node's command after --, e.g. -- ray start --block --address HEAD:6379")
    if args.backoff <= 0:
        parser.error("--backoff must be above 0 seconds")
    try:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        return Supervisor(command, args.log, args.backoff).run()
    except OSError as e:  # the command or the log cannot be opened: one line, not a traceback
        print(f"supervise: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
