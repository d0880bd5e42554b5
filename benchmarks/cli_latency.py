"""Wall time of `groove --help`, of every subcommand's ``--help`` and of refusing a
mistyped config key; one JSON line each.

    python benchmarks/cli_latency.py [--repeats 5]

The median of ``--repeats`` runs of the installed console script (a fresh interpreter
each time, as a user's shell starts it). The CLI imports JAX, Ray and MLflow only where
a command runs, so help comes back in well under a second; `groove train -o
curriculum.replay_prbo=1` (``cli_refuse_s``) is refused by the JAX-free schema check
(`services.config.schema`) before any of them is imported.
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
        report("cli_help_s", [exe, *cmd, "--help"], 0, args.repeats)
    report("cli_refuse_s", [exe, "train", "-o", "curriculum.replay_prbo=1"], 2, args.repeats)


def report(figure: str, argv: list[str], want_code: int, repeats: int) -> None:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        code = subprocess.run(argv, capture_output=True).returncode
        times.append(time.perf_counter() - t)
        if code != want_code:
            raise SystemExit(f"{' '.join(argv)} exited {code}, not {want_code}")
    command = " ".join(["groove", *argv[1:]])
    print(json.dumps({"figure": figure, "value": round(statistics.median(times), 3), "unit": "s",
                      "config": {"command": command, "repeats": repeats}, "machine": machine()}), flush=True)


if __name__ == "__main__":
    main()
