"""Before/after of a benchmark: two source trees measured alternately in one invocation.

    git worktree add /tmp/base <old commit>
    python benchmarks/ab.py --base /tmp/base [--new TREE] [--bench meta_step.py] [--each-tree-script] \
        [--alternations 3] [--out FILE] -- --cells gru --scores uniform --steps 20 --warmup 4

Each alternation runs the benchmark once on the base tree and once on the new one (this
checkout unless ``--new``; a fresh process each, the order flipped every alternation), so
both run under the same load. By default the script is the new tree's, run with the
other tree's code first on the path: only the code differs, not the measuring. With
``--each-tree-script`` each tree runs its own copy, for a benchmark whose imports moved
between the two (`scaling.py` across the `services/` layout). Every JSON line of the runs
is printed and appended to ``--out`` with ``tree`` (base/new), its commit, the
alternation and the load average before the run; at the end, one ``ab_summary`` line per
figure gives both medians and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
NEW = HERE.parent


def commit(tree: Path) -> str:
    out = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return out.stdout.strip() + ("+dirty" if dirty else "")


def run(tree: Path, script: Path, bench_args: list[str]) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([sys.executable, str(script), *bench_args], cwd=tree, env=env,
                          capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"{script.name} failed on {tree}: {proc.stderr.strip().splitlines()[-1:]}")
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, type=Path, help="the old commit's worktree")
    p.add_argument("--new", type=Path, default=NEW, help="the new tree (default: this checkout)")
    p.add_argument("--bench", default="meta_step.py", help="a script in benchmarks/")
    p.add_argument("--each-tree-script", action="store_true", help="each tree runs its own copy of --bench")
    p.add_argument("--alternations", type=int, default=3)
    p.add_argument("--out", type=Path, default=None, help="append every JSON line here too")
    p.add_argument("bench_args", nargs=argparse.REMAINDER, help="after --: the benchmark's flags")
    args = p.parse_args()
    for flag, tree in (("--base", args.base), ("--new", args.new)):
        if not (tree / "groove_core").is_dir():
            p.error(f"{flag} {tree} holds no groove_core")
    bench_args = [a for a in args.bench_args if a != "--"]
    trees = {"base": args.base.resolve(), "new": args.new.resolve()}
    script = {name: (tree if args.each_tree_script else NEW) / "benchmarks" / args.bench for name, tree in trees.items()}
    for name, path in script.items():
        if not path.is_file():
            p.error(f"--bench {args.bench}: no {path}")
    commits = {name: commit(tree) for name, tree in trees.items()}
    rows = []
    out = args.out.open("a") if args.out else None
    for i in range(args.alternations):
        for name in (("base", "new") if i % 2 == 0 else ("new", "base")):
            load = os.getloadavg()[0]
            for row in run(trees[name], script[name], bench_args):
                row.update(tree=name, commit=commits[name], alternation=i, load1_before=round(load, 2))
                rows.append(row)
                line = json.dumps(row)
                print(line, flush=True)
                if out:
                    out.write(line + "\n")
    figures = sorted({(r["figure"], json.dumps(r["config"], sort_keys=True)) for r in rows})
    for figure, conf in figures:
        vals = {name: [r["value"] for r in rows if r["figure"] == figure and json.dumps(r["config"], sort_keys=True) == conf
                       and r["tree"] == name] for name in trees}
        med = {name: statistics.median(v) for name, v in vals.items() if v}
        if len(med) < 2:
            continue
        summary = {"figure": "ab_summary", "of": figure, "config": json.loads(conf), "base": med["base"], "new": med["new"],
                   "new_over_base": med["new"] / med["base"] if med["base"] else None, "n": len(vals["new"]),
                   "commits": commits, "loads": [r["load1_before"] for r in rows if r["figure"] == figure]}
        line = json.dumps(summary)
        print(line, flush=True)
        if out:
            out.write(line + "\n")
    if out:
        out.close()


if __name__ == "__main__":
    main()
