"""The pre-registered confirmation of GROOVE against LPG (docs/preregistration.md). Resumable.

    python experiments/confirmation.py --out DIR --train-tree TREE [--phase train|confirm|last|variants|all]
                                       [--seeds 3-7] [--tiny] [--arm NAME=SCORE[:KEY=VALUE,...]]...
                                       [--train-commit COMMIT]

``--arm`` (after the confirmation: issue 20 §5's fidelity arms) replaces the two arms with the
ones named, each a score and overrides on top of the confirmation's configuration, trained by
the same tree so that only those overrides differ; e.g. ``--arm groove_cap160=algorithmic_regret:
curriculum.capacity=160`` (a buffer that fills by mid-run), with ``--out`` a directory of its own.
An arm whose code the confirmation's tree lacks (PVL and L1 as PLR defines them) trains at a
later commit, ``--train-commit``. Its controls are then either trained by that commit too or
shown to train as TRAIN_COMMIT does (`experiments/same_training.py`: the same η bit for bit).

Everything this script decides was fixed in the pre-registration before its first run:

1. **Training.** Each (arm, seed) is one ``groove train`` of the `cpu` preset with the first
   campaign's overrides (`experiments/groove_vs_lpg.py`: validation on 32 levels × 2 agent
   seeds at each level's lifetime, every meta-step logged), run from ``TREE``, a `git
   worktree` of `TRAIN_COMMIT`, the training code of seeds 0–2. ``trained.json`` records the
   run id, the tree's commit and its `groove_core` tree hash, the config's hash (with and
   without the seed), and the two η files.
   The run directory's committed files (``trained.json``, the η files, the scores) are all
   that later phases need: a campaign resumes from a clone, without checkpoints.
2. **η files.** The best validated checkpoint (the selected η) and the last one, exported
   by the same tree that trained them: ``eta_best.groove``, ``eta_last.groove``.
3. **Scoring**, from the η files only, by this checkout's meta-test code, into
   ``<set>.<which>.json``; each result names its arm, run, step and η's sha256:
   - ``confirm``: `CONFIRMATORY` sets with the best η (the primary test reads these);
   - ``last``: the same sets with the last η (reported beside it);
   - ``variants``: `VARIANTS` with the best η (what the maze gain is made of).
   A2C normalisers come from (and go to) the first campaign's cache, so the 16 old mazes are
   normalised exactly as they were for seeds 0–2.

Phases run in that order for every run before the next phase, so a campaign cut short has
the primary data of as many runs as possible. Finished files are skipped; an interrupted
training resumes from its checkpoint. ``--tiny`` checks the pipeline at toy sizes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import subprocess
import sys

ARMS = {"groove": "algorithmic_regret", "lpg": "uniform"}
ARM_OVERRIDES: dict[str, list[str]] = {}  # the fidelity arms' overrides (`--arm`)
SEEDS = (3, 4, 5, 6, 7)
# The commit seeds 0–2 were trained at (groove-2, lpg-0..2; groove-0 and -1 at 3e17207 and
# 4c34fc1, whose groove_core and training code differ from it only in a docstring and a
# branch taken when every learner has died): see docs/preregistration.md.
TRAIN_COMMIT = "e360fff563fcaf3514d293d8bcf05b54a2c6d710"
EXPERIMENT = "groove-vs-lpg-confirm"

# Set name -> (level names, agent seeds). Budgets are each level's own lifetime; A2C
# normalisers use 2 baseline seeds, as the first campaign's did.
CONFIRMATORY = {
    "mazes16": ("maze:16", 2),  # the first campaign's 16 mazes (generator 0)
    "mazes64": ("maze_g1:64", 2),  # 64 fresh mazes of generator 1
    "heldout": ("heldout:64", 2),  # 64 held-out levels of the training distribution
}
VARIANTS = {
    "openmaze64": ("openmaze_g1:64", 2),  # the fresh mazes' objects, no maze walls
    "maze7_64": ("maze7_g1:64", 2),  # 7×7 mazes
    "maze150_64": ("maze150_g1:64", 2),  # the fresh mazes at the training lifetime (150)
}
TRAIN_OVERRIDES = ["log_every=1", "metatest_levels=32", "metatest_seeds=2", "metatest_updates=null"]
FULL = {"preset": "cpu", "overrides": TRAIN_OVERRIDES, "count": None, "updates": None}
TINY = {"preset": "smoke", "overrides": ["metatest_every=3", "metatest_levels=2", "metatest_seeds=1",
                                         "metatest_updates=3"], "count": 2, "updates": 3}
BASELINE_SEEDS = 2


def run_name(arm: str, seed: int) -> str:
    return f"{arm}-{seed}"


def sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _git(tree: pathlib.Path, *args: str) -> str:
    return subprocess.run(["git", *args], capture_output=True, text=True, cwd=tree, check=True).stdout.strip()


def check_train_tree(tree: pathlib.Path, tiny: bool, commit: str = TRAIN_COMMIT) -> dict:
    """The tree must be ``commit`` with nothing changed in its code; a toy run may use any."""
    head = _git(tree, "rev-parse", "HEAD")
    dirty = _git(tree, "status", "--porcelain", "--", "groove_core", "services")
    if not tiny and (head != commit or dirty):
        raise SystemExit(f"--train-tree {tree} is at {head[:10]}{' with changes' if dirty else ''}; "
                         f"this campaign trains at {commit[:10]} (git worktree add TREE {commit[:10]})")
    return {"train_commit": head, "core_tree": _git(tree, "rev-parse", "HEAD:groove_core")}


def tree_cli(tree: pathlib.Path, argv: list[str], log: pathlib.Path, home: pathlib.Path) -> int:
    """``groove ARGV`` as the tree's own code runs it (its directory first on the path)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "GROOVE_HOME": str(home)}
    with open(log, "a") as f:
        return subprocess.call([sys.executable, "-m", "services.cli", *argv], cwd=tree, env=env, stdout=f,
                               stderr=subprocess.STDOUT)


def config_hashes(config: dict) -> dict:
    """sha256 of the resolved config, with the seed and without it (equal across a arm's runs)."""
    def h(c):
        return hashlib.sha256(json.dumps(c, sort_keys=True).encode()).hexdigest()

    without_seed = {k: v for k, v in config.items() if k != "seed"}
    return {"config_sha256": h(config), "config_sha256_without_seed": h(without_seed)}


def parse_arm(text: str) -> tuple[str, str, list[str]]:
    """``NAME=SCORE[:KEY=VALUE,...]`` -> (name, score, overrides)."""
    name, _, rest = text.partition("=")
    score_name, _, overrides = rest.partition(":")
    if not name or not score_name:
        raise argparse.ArgumentTypeError(f"--arm {text!r}: expected NAME=SCORE[:KEY=VALUE,...]")
    return name, score_name, [o for o in overrides.split(",") if o]


def train(out: pathlib.Path, tree: pathlib.Path, arm: str, seed: int, plan: dict, code: dict) -> None:
    d = out / "runs" / run_name(arm, seed)
    if (d / "trained.json").exists():
        return
    d.mkdir(parents=True, exist_ok=True)
    ckpt, uri, home = d / "ckpt", f"sqlite:///{out.resolve() / 'mlflow.db'}", out.resolve() / "home"
    if any(ckpt.glob("*/meta")):
        argv = ["train", "--resume", str(ckpt.resolve()), "--tracking-uri", uri]
    else:
        argv = ["train", "--preset", plan["preset"], "--checkpoint-dir", str(ckpt.resolve()), "--tracking-uri", uri]
        for o in [f"seed={seed}", f"curriculum.score={ARMS[arm]}", f"experiment={EXPERIMENT}", *plan["overrides"],
                  *ARM_OVERRIDES.get(arm, [])]:
            argv += ["-o", o]
    if tree_cli(tree, argv, d / "train.log", home) != 0:
        raise SystemExit(f"{run_name(arm, seed)}: groove train exited non-zero; see {d / 'train.log'}")
    etas = {}
    for which, name in (("best", "eta_best.groove"), ("latest", "eta_last.groove")):
        path = d / name
        if tree_cli(tree, ["export-eta", "--checkpoint", str(ckpt.resolve()), "--which", which, "--out",
                       str(path.resolve())], d / "train.log", home) != 0:
            raise SystemExit(f"{run_name(arm, seed)}: export-eta --which {which} failed; see {d / 'train.log'}")
        etas[which] = {"file": name, "sha256": sha256(path), "bytes": path.stat().st_size}
    meta = _latest_meta(ckpt)
    record = {"arm": arm, "seed": seed, "run": run_name(arm, seed), "score": ARMS[arm],
              "overrides": ARM_OVERRIDES.get(arm, []), "run_id": meta.get("run_id"),
              **code, **config_hashes(meta["config"]), "eta": etas, "curves": curves(out, meta.get("run_id")),
              "config": meta["config"]}
    (d / "trained.json").write_text(json.dumps(record, indent=1) + "\n")


def _latest_meta(ckpt: pathlib.Path) -> dict:
    """The newest intact checkpoint's meta (config, run id), read by this checkout's
    checkpointer: the format is the training tree's too (checked by a --tiny run at TRAIN_COMMIT)."""
    from services import checkpoints

    return checkpoints.Checkpointer(ckpt).latest_meta()


def curves(out: pathlib.Path, run_id: str | None) -> dict:
    """Validation IQM and meta-gradient norm by step, from the run's MLflow record."""
    from mlflow import MlflowClient

    if run_id is None:
        return {}
    client = MlflowClient(f"sqlite:///{out.resolve() / 'mlflow.db'}")
    hist = lambda k: sorted((m.step, m.value) for m in client.get_metric_history(run_id, k))  # noqa: E731
    return {"validation_iqm": hist("validation/gridworld_iqm"), "grad_norm": hist("meta/grad_norm")}


def request(names: str, seeds: int, plan: dict, job):
    from groove_core.evaluation import suites
    from services.metatest import SuiteRequest

    kind, _, count = names.partition(":")
    n = plan["count"] or int(count)
    envs = (tuple(suites.heldout_name(i) for i in range(n)) if kind == "heldout"
            else suites.get_suite("gridworld").resolve_envs([f"{kind}:{n}"]))
    budget = suites.Budget(updates=plan["updates"], num_envs=job.meta.num_envs, eval_episodes=job.eval_episodes)
    return SuiteRequest("gridworld", envs, 1 if plan["count"] else seeds, budget, BASELINE_SEEDS,
                        level_dist=job.levels if kind == "heldout" else None)


def score(out: pathlib.Path, cache_dir: pathlib.Path, arm: str, seed: int, sets: dict, which: str,
          plan: dict) -> None:
    from services import metatest
    from services.config import job as config
    from services.metatest.baseline_cache import BaselineCache

    d = out / "runs" / run_name(arm, seed)
    todo = [s for s in sets if not (d / f"{s}.{which}.json").exists()]
    if not todo or not (d / "trained.json").exists():
        return
    record = json.loads((d / "trained.json").read_text())
    eta_file = d / record["eta"][which]["file"]
    if sha256(eta_file) != record["eta"][which]["sha256"]:
        raise SystemExit(f"{eta_file}: its sha256 is not the one trained.json recorded")
    source = metatest.load_eta_file(eta_file)
    job = config.from_dict(record["config"])  # the level distribution and budgets: no checkpoint needed
    provenance = {"arm": arm, "run": run_name(arm, seed), "seed": seed, "run_id": record["run_id"],
                  "checkpoint": which, "step": source.step, "eta_file": eta_file.name,
                  "eta_sha256": record["eta"][which]["sha256"], "train_commit": record["train_commit"],
                  "score_commit": _head()}
    cache = BaselineCache(cache_dir)
    for name in todo:
        req = request(*sets[name], plan, job)
        result = metatest.run_metatest([req], source.rule, source.eta, metatest.InProcessExecutor(), cache, reps=500,
                                       info={"method": arm, "checkpoint": which, "source": provenance})
        metatest.write_json(d / f"{name}.{which}.json", {**result["gridworld"], "set": name, "levels": sets[name][0]})
        print(json.dumps({"scored": run_name(arm, seed), "set": name, "which": which}), flush=True)


_HEAD: list[str] = []


def _head() -> str:
    if not _HEAD:
        here = pathlib.Path(__file__).resolve().parents[1]
        dirty = _git(here, "status", "--porcelain", "--", "groove_core", "services", "experiments")
        _HEAD.append(_git(here, "rev-parse", "HEAD") + ("+dirty" if dirty else ""))
    return _HEAD[0]


def parse_seeds(text: str) -> tuple[int, ...]:
    lo, _, hi = text.partition("-")
    return tuple(range(int(lo), int(hi or lo) + 1))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--train-tree", required=True, type=pathlib.Path, help=f"a git worktree of {TRAIN_COMMIT[:10]}")
    p.add_argument("--baselines", type=pathlib.Path, default=None,
                   help="the A2C normaliser cache (default: the first campaign's, beside DIR)")
    p.add_argument("--phase", default="all", choices=("train", "confirm", "last", "variants", "all"))
    p.add_argument("--seeds", default="3-7", type=parse_seeds)
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--train-commit", default=TRAIN_COMMIT,
                   help="with --arm only: the commit the tree must be at, for arms whose code the confirmation's "
                        "tree lacks (see experiments/same_training.py for their controls)")
    p.add_argument("--arm", action="append", type=parse_arm, default=[],
                   help="NAME=SCORE[:KEY=VALUE,...], instead of groove and lpg (repeatable)")
    args = p.parse_args(argv)
    if args.arm:
        ARMS.clear()
        for name, score_name, overrides in args.arm:
            ARMS[name] = score_name
            ARM_OVERRIDES[name] = overrides
    if args.train_commit != TRAIN_COMMIT and not args.arm:
        p.error("--train-commit: the confirmation's own arms train at TRAIN_COMMIT; give --arm with it")
    plan = TINY if args.tiny else FULL
    try:
        commit = _git(args.train_tree.resolve(), "rev-parse", "--verify", f"{args.train_commit}^{{commit}}")
    except subprocess.CalledProcessError:
        p.error(f"--train-commit {args.train_commit}: not a commit of {args.train_tree}")
    code = check_train_tree(args.train_tree.resolve(), args.tiny, commit)
    _head()  # fixed now: later edits to the checkout must not relabel this campaign's scores
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / ".gitignore").write_text("runs/*/ckpt/\nruns/*/train.log\nmlflow.db\nmlartifacts/\nhome/\n*.lock\n")
    cache = args.baselines or out.parent / "baselines"
    runs = [(arm, seed) for seed in args.seeds for arm in ARMS]  # arms interleaved: a cut-short campaign stays balanced
    phases = ("train", "confirm", "last", "variants") if args.phase == "all" else (args.phase,)
    for phase in phases:
        for arm, seed in runs:
            if phase == "train":
                train(out, args.train_tree.resolve(), arm, seed, plan, code)
                score(out, cache, arm, seed, CONFIRMATORY, "best", plan)  # the primary data as soon as it can be
            elif phase == "confirm":
                score(out, cache, arm, seed, CONFIRMATORY, "best", plan)
            elif phase == "last":
                score(out, cache, arm, seed, CONFIRMATORY, "latest", plan)
            else:
                score(out, cache, arm, seed, VARIANTS, "best", plan)
            print(json.dumps({"done": run_name(arm, seed), "phase": phase}), flush=True)


if __name__ == "__main__":
    main()
