"""Does a later commit train what an earlier one trained? η bit for bit after N meta-steps.

    python experiments/same_training.py --trees $OLD_TREE $NEW_TREE \
        [--preset cpu] [--steps 60] [-o curriculum.score=algorithmic_regret ...] [--out DIR]
    python experiments/same_training.py --eta-files A.groove B.groove ...

Each tree trains ``--steps`` meta-steps of ``--preset`` at one seed with its own code
(`tree_cli`: ``python -m services.cli`` with the tree first on the path, in a fresh home, MLflow store and
checkpoint directory), exports its last η, and the η of every tree are compared leaf by leaf
(this checkout's reader loads the η files: the format is stable across the trees compared).
One JSON line per tree, then one line with the largest absolute difference of each leaf
against the first tree's and whether all are identical.

Why: a fidelity arm trained at a later commit is compared with runs an older commit trained.
If the two commits train the control configuration to the same η, the older runs are that
arm's controls, with nothing but the arm's own change between them. A run long enough for
lifetimes to end, the buffer to fill past ``min_fill`` and replays to start (60 steps of the
`cpu` preset: about 50 ended lifetimes, 35 stored levels) covers the curriculum's code too;
the validation meta-test is pushed past the run so that only training is compared.

``--eta-files`` compares η files already trained (the first is the reference), with nothing
trained: a whole campaign run of one commit against the same (arm, seed) of another, e.g. a
fidelity campaign's control run against the confirmation's, where 60 steps would leave the
late steps unchecked.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def tree_cli(tree: Path, argv: list[str], log: Path, home: Path) -> int:
    """``groove ARGV`` as the tree's own code runs it (its directory first on the path)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "GROOVE_HOME": str(home)}
    with open(log, "a") as f:
        return subprocess.call([sys.executable, "-m", "services.cli", *argv], cwd=tree, env=env, stdout=f,
                               stderr=subprocess.STDOUT)


def train(tree: Path, work: Path, preset: str, steps: int, seed: int, overrides: list[str]) -> Path:
    """The η file of ``steps`` meta-steps trained by ``tree``'s code."""
    ckpt, eta = work / "ckpt", work / "eta.groove"
    argv = ["train", "--preset", preset, "--checkpoint-dir", str(ckpt), "--tracking-uri",
            f"sqlite:///{work / 'mlflow.db'}", "-o", f"seed={seed}", "-o", f"max_steps={steps}",
            "-o", f"checkpoint_every={steps}", "-o", f"metatest_every={100 * steps}"]
    for o in overrides:
        argv += ["-o", o]
    for args in (argv, ["export-eta", "--checkpoint", str(ckpt), "--which", "latest", "--out", str(eta)]):
        if tree_cli(tree, args, work / "log", work / "home") != 0:
            raise SystemExit(f"{tree}: groove {args[0]} failed; see {work / 'log'}")
    return eta


def leaves(eta_file: Path) -> list[np.ndarray]:
    import jax

    from services import metatest

    return [np.asarray(x) for x in jax.tree.leaves(metatest.load_eta_file(eta_file).eta)]


def max_abs_diffs(ref: list[np.ndarray], others: list[list[np.ndarray]]) -> tuple[list, bool]:
    """Each other η's largest |difference| per leaf against ``ref`` (None where the shapes or
    the leaf count differ), and whether every one is exactly 0."""
    diffs = [[float(np.max(np.abs(a - b))) if a.shape == b.shape else None for a, b in zip(ref, other)]
             if len(other) == len(ref) else None for other in others]
    return diffs, all(d is not None and all(x == 0.0 for x in d) for d in diffs)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--trees", nargs="+", type=Path, help="git worktrees; the first is the reference")
    what.add_argument("--eta-files", nargs="+", type=Path, help="η files to compare, trained already; the first is "
                                                                 "the reference")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("-o", "--override", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, default=None, help="keep each tree's run here (default: a temporary directory)")
    args = p.parse_args(argv)
    if args.eta_files:
        missing = [f for f in args.eta_files if not f.is_file()]
        if missing:
            p.error(f"--eta-files: {missing[0]} is not a file")
        try:
            got = [leaves(f) for f in args.eta_files]
        except ValueError as e:  # not an η file, or a damaged one
            p.error(f"--eta-files: {e}")
        diffs, same = max_abs_diffs(got[0], got[1:])
        print(json.dumps({"eta_files": [str(f) for f in args.eta_files], "max_abs_diff_per_leaf": diffs,
                          "identical": same}), flush=True)
        return
    for tree in args.trees:
        if not (tree / "services").is_dir():
            p.error(f"--trees: {tree} is not a groove checkout")
    root = args.out or Path(tempfile.mkdtemp(prefix="same-training-"))
    got = []
    for i, tree in enumerate(args.trees):
        work = root / f"{i}-{tree.name}"
        if work.exists():
            p.error(f"--out: {work} exists; give a directory without a run of this tree in it")
        work.mkdir(parents=True)
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True).stdout.strip()
        got.append(leaves(train(tree.resolve(), work.resolve(), args.preset, args.steps, args.seed, args.override)))
        print(json.dumps({"commit": commit, "leaves": len(got[-1])}), flush=True)  # a tree's path names only one machine
    diffs, same = max_abs_diffs(got[0], got[1:])
    print(json.dumps({"preset": args.preset, "steps": args.steps, "seed": args.seed, "overrides": args.override,
                      "max_abs_diff_per_leaf": diffs, "identical": same}), flush=True)


if __name__ == "__main__":
    main()
