"""`groove ui`: the MLflow UI for the groove tracking store, on this machine only.

    groove ui [--tracking-uri URI] [--port PORT] [--verbose]

Serves the default store (``<groove home>/mlflow.db``, or ``$MLFLOW_TRACKING_URI``) or
``--tracking-uri`` at http://127.0.0.1:PORT until Ctrl-C. Loopback only: the store
holds everything about the runs, so reach it from elsewhere through an SSH tunnel
(``ssh -L 5000:127.0.0.1:5000 host``), never by binding a public address.

It is ``mlflow server`` made small: one worker and no job-execution processes
(``--workers 1``, ``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false``: 2 processes and about
5 s to start instead of 16 and 20 s), telemetry off. Artifacts are not proxied: runs
keep file locations next to the database (see `groove train`), which the server reads
directly; experiments created in the UI get ``<db dir>/mlartifacts`` too, never the
current directory. Only loopback ``Host`` headers are served (``--allowed-hosts``; any
port, for a tunnel from another local port), so a web page that rebinds its own name to
127.0.0.1 cannot read the store through the user's browser.

The server runs tethered (`services.runtime.tether`): it stops when ``groove ui`` does, however
``groove ui`` ends, SIGKILL included. Its own output (uvicorn's start lines, MLflow's
warnings, the tracebacks of MLflow 3.18's assistant endpoint, which 500s without a
provider configured and cannot be switched off) goes to ``ui.log`` in the groove home;
no access log is written. The console gets groove's lines only: the URL once the server
answers, with how long that took. ``--verbose`` shows the server's output on the console
instead, with an access line per request.

The assistant's panel cannot be switched off from the server; in the browser, the × at
the top right of the panel closes it, and MLflow remembers that per browser (local
storage, ``mlflow.assistant.panelOpen``).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

from services.cli.common import interrupt_on_stop_signals
from services.runtime import paths, tether
from services.runtime.errors import RuntimeFailure, UsageError

HOST = "127.0.0.1"
DEFAULT_PORT = 5000
# MLflow's own default would also admit private addresses (10.*, 192.168.*, ...).
ALLOWED_HOSTS = "127.0.0.1,127.0.0.1:*,localhost,localhost:*"
READY_TIMEOUT_S = 180.0  # how long to wait for the server's first answer before saying so


def add_parser(sub) -> None:
    p = sub.add_parser(
        "ui",
        help="serve the MLflow UI for the groove tracking store on 127.0.0.1",
        description="Start the MLflow UI for the default groove store (or --tracking-uri) on 127.0.0.1.",
    )
    p.add_argument("--tracking-uri", default=None, help="MLflow store to show (default: sqlite store under the groove home)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port on 127.0.0.1 (default {DEFAULT_PORT})")
    p.add_argument("--verbose", action="store_true",
                   help="the server's own output on the console, with an access line per request (default: ui.log)")
    p.set_defaults(run=run)


def server_command(uri: str, port: int, access_log: bool = False) -> list[str]:
    """The ``mlflow server`` command line for ``uri`` on loopback ``port``."""
    cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", uri,
           "--host", HOST, "--port", str(port), "--workers", "1", "--no-serve-artifacts",
           "--allowed-hosts", ALLOWED_HOSTS]
    if not access_log:
        cmd += ["--uvicorn-opts", "--no-access-log"]
    db = paths.sqlite_path(uri)
    if db is not None:
        cmd += ["--default-artifact-root", (db.parent / "mlartifacts").as_uri()]
    return cmd


def server_env() -> dict[str, str]:
    env = dict(os.environ)
    env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] = "false"
    env["MLFLOW_DISABLE_TELEMETRY"] = "true"
    env["DO_NOT_TRACK"] = "true"
    return env


def _check(uri: str, port: int) -> None:
    if not 1 <= port <= 65535:
        raise UsageError(f"--port {port}: expected 1..65535")
    if uri.split("://", 1)[0] in ("http", "https"):
        raise UsageError(f"--tracking-uri {uri} is a tracking server already: open it in a browser")
    db = paths.sqlite_path(uri)
    if db is not None and not db.parent.is_dir():
        raise RuntimeFailure(f"MLflow tracking URI {uri}: directory {db.parent} does not exist (no run has been tracked there)")
    with socket.socket() as s:
        try:
            s.bind((HOST, port))
        except OSError as e:
            raise RuntimeFailure(f"port {port} on {HOST} is in use ({e.strerror or e}); pick another with --port") from None


def run(args) -> int:
    uri = args.tracking_uri or paths.default_tracking_uri()
    _check(uri, args.port)
    # Ctrl-C and SIGTERM stop it, even where SIGINT came in ignored (a test runner started
    # in the background by a shell hands SIG_IGN down to its children, and Python keeps it).
    proc = None
    log_path = paths.groove_home() / "ui.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with interrupt_on_stop_signals(), open(log_path, "ab") as log:
        try:
            # The tether holds the read end of stdin: when this process ends, by any means, the
            # server's process group is stopped. Its own session: a terminal's Ctrl-C reaches
            # this process only, which then stops the server in order.
            t0 = time.monotonic()
            out = None if args.verbose else log  # None: this console's
            proc = subprocess.Popen([sys.executable, tether.__file__, *server_command(uri, args.port, args.verbose)],
                                    env=server_env(), stdin=subprocess.PIPE, stdout=out, stderr=out,
                                    start_new_session=True)
            where = "its output below" if args.verbose else f"its log: {log_path}"
            print(f"groove ui: starting the MLflow server for {uri} ({where})", flush=True)
            ready = _wait_ready(proc, args.port)
            if ready:
                # MLflow 3.18's sidebar defaults to its GenAI view, a per-browser choice (localStorage
                # "mlflow.workflowType"); this query opens the model-training view, runs first.
                print(f"groove ui: MLflow UI at http://{HOST}:{args.port}/#/experiments?"
                      f"workflowType=machine_learning (ready in {time.monotonic() - t0:.0f} s; Ctrl-C to stop)",
                      flush=True)
            elif proc.poll() is None:
                print(f"groove ui: no answer from the server after {READY_TIMEOUT_S:.0f} s; still waiting "
                      f"(see {log_path})", flush=True)
            code = proc.wait()
        except KeyboardInterrupt:
            if proc is not None:
                _stop(proc)
            print("groove ui: stopped", file=sys.stderr, flush=True)
            return 0
    if code != 0:
        raise RuntimeFailure(f"the MLflow server exited with code {code}; its log: {log_path}")
    return 0


def _wait_ready(proc: subprocess.Popen, port: int) -> bool:
    """Whether the server answered ``/health`` within `READY_TIMEOUT_S` (False also when it
    exited first)."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with urllib.request.urlopen(f"http://{HOST}:{port}/health", timeout=2) as r:
                if r.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.25)
    return False


def _stop(proc: subprocess.Popen) -> None:
    """Close the tether's pipe and wait while it stops the server (SIGTERM, then SIGKILL
    after its grace), so the port is free when this returns."""
    proc.stdin.close()
    try:
        proc.wait(timeout=tether.GRACE_S + 20)
    except subprocess.TimeoutExpired:  # not seen; never hang Ctrl-C on it
        proc.kill()
        proc.wait()
