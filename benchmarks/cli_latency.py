"""Wall time of `groove --help` and of every subcommand's ``--help``; one JSON line each.

    python benchmarks/cli_latency.py [--repeats 5]

The median of ``--repeats`` runs of the installed console script (a fresh interpreter
each time, as a user's shell starts it). The CLI imports JAX, Ray and MLflow only where
a command runs, so help comes back in well under a second.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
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
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            subprocess.run([exe, *cmd, "--help"], check=True, capture_output=True)
            times.append(time.perf_counter() - t)
        print(json.dumps({"figure": "cli_help_s", "value": round(statistics.median(times), 3), "unit": "s",
                          "config": {"command": " ".join(["groove", *cmd, "--help"]), "repeats": args.repeats},
                          "machine": machine()}), flush=True)


if __name__ == "__main__":
    main()
