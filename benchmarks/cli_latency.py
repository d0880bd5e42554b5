"""Wall time of `groove --help`, of every subcommand's ``--help``, of refusing a mistyped
config key and of `groove ui` until its server answers; one JSON line each.

    python benchmarks/cli_latency.py [--repeats 5]

The median of ``--repeats`` runs of the installed console script (a fresh interpreter
each time, as a user's shell starts it). The CLI imports JAX, Ray and MLflow only where
a command runs, so help comes back in well under a second; `groove train -o
curriculum.replay_prbo=1` (``cli_refuse_s``) is refused by the JAX-free schema check
(`services.config.schema`) before any of them is imported. ``ui_start_s``: from starting
`groove ui` (on a free loopback port, a fresh groove home with an empty store) until it
prints the URL, which it does once the server answers ``/health``; then Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from env_throughput import machine  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    exe = shutil.which("groove") or str(Path(sys.executable).parent / "groove")
    from services.cli import build_parser

    commands = [[]] + [[name] for name in build_parser()._subparsers._group_actions[0].choices]
    for cmd in commands:
        report("cli_help_s", [exe, *cmd, "--help"], 0, args.repeats)
    report("cli_refuse_s", [exe, "train", "-o", "curriculum.replay_prbo=1"], 2, args.repeats)
    times = [ui_start(exe) for _ in range(args.repeats)]
    emit("ui_start_s", times, "groove ui --port FREE", args.repeats)


def report(figure: str, argv: list[str], want_code: int, repeats: int) -> None:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        code = subprocess.run(argv, capture_output=True).returncode
        times.append(time.perf_counter() - t)
        if code != want_code:
            raise SystemExit(f"{' '.join(argv)} exited {code}, not {want_code}")
    emit(figure, times, " ".join(["groove", *argv[1:]]), repeats)


def emit(figure: str, times: list[float], command: str, repeats: int) -> None:
    print(json.dumps({"figure": figure, "value": round(statistics.median(times), 3), "unit": "s",
                      "config": {"command": command, "repeats": repeats}, "machine": machine()}), flush=True)


def ui_start(exe: str) -> float:
    """Seconds from starting `groove ui` until it prints its URL (the server answered)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory(prefix="groove-ui-bench-") as home:
        env = {**os.environ, "GROOVE_HOME": home}
        env.pop("MLFLOW_TRACKING_URI", None)
        t = time.perf_counter()
        proc = subprocess.Popen([exe, "ui", "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, env=env)
        try:
            for line in proc.stdout:
                if "MLflow UI at http://127.0.0.1" in line:
                    return time.perf_counter() - t
            raise SystemExit(f"groove ui ended without its URL (exit {proc.wait()})")
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=60)


if __name__ == "__main__":
    main()
