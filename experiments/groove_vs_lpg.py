"""Does the curriculum matter? GROOVE (algorithmic regret) against LPG (uniform) and the
other scores, with meta-training seeds as the unit of evidence. Resumable.

    python experiments/groove_vs_lpg.py --out DIR [--arms groove:3,lpg:3,pvl:1,l1:1,optimal_regret:1]
                                        [--tiny]

1. **Runs.** Each (arm, seed) is one `groove train` of the `cpu` preset (800 meta-steps)
   with its curriculum score, into ``DIR/runs/<arm>-<seed>/`` and the store
   ``DIR/mlflow.db``. Its periodic meta-test is the *validation* set: 32 levels of the
   training distribution under their own key, 2 agent seeds, each level's lifetime; the
   run keeps the best validated checkpoint. A finished run is skipped; an interrupted one
   is resumed (``--resume``).
2. **Selection.** Each run's η is its best validated checkpoint. Nothing below chooses.
3. **Test sets**, per run, each written to ``DIR/runs/<arm>-<seed>/<set>.json`` and skipped
   when there:
   - ``heldout``: 64 levels of the training distribution under another key, 2 agent seeds;
   - ``handcrafted``: the five levels × 8 layout seeds, 1 agent seed, 2500 updates;
   - ``mazes``: 16 perfect 13×13 mazes, 1000 updates, 2 agent seeds;
   - ``minatar``: the four games, 1000 agent updates (the paper: 100k), 2 agent seeds.
   Scores are A2C-normalised at equal budgets (MinAtar too); agent seeds are averaged per
   task, so the matrix is runs × tasks.
4. **Statistics** per arm and set: rliable's stratified bootstrap over runs within each
   task (95 % CIs): IQM, mean, optimality gap, the lower half's mean, the fraction of
   tasks under 75 % of A2C; MinAtar per game; and per arm the collapse count (runs whose
   meta-gradient norm exceeded 100 and whose validation score then fell by more than 0.2).
   Written to ``DIR/groove_vs_lpg.json`` (CIs as [low, high]) with figures.

``--tiny`` runs the whole pipeline at toy sizes (smoke preset, a few updates) to check it.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

import numpy as np

SCORES = {"groove": "algorithmic_regret", "lpg": "uniform", "pvl": "positive_value_loss", "l1": "l1_value_loss",
          "optimal_regret": "optimal_regret"}
DEFAULT_ARMS = "groove:3,lpg:3,pvl:1,l1:1,optimal_regret:1"
FULL = {"preset": "cpu", "validation": ["metatest_levels=32", "metatest_seeds=2", "metatest_updates=null"],
        "heldout": (64, 2, None), "handcrafted": (8, 1, None), "mazes": (16, 2, None), "minatar": (2, 1000)}
TINY = {"preset": "smoke", "validation": ["metatest_every=3", "metatest_levels=2", "metatest_seeds=1",
                                           "metatest_updates=3"],
        "heldout": (2, 1, 3), "handcrafted": (1, 1, 3), "mazes": (1, 1, 3), "minatar": (1, 2)}


def run_dir(out: pathlib.Path, arm: str, seed: int) -> pathlib.Path:
    return out / "runs" / f"{arm}-{seed}"


def train(out: pathlib.Path, arm: str, seed: int, plan: dict) -> None:
    d = run_dir(out, arm, seed)
    if (d / "trained.json").exists():
        return
    d.mkdir(parents=True, exist_ok=True)
    ckpt = d / "ckpt"
    uri = f"sqlite:///{out.resolve() / 'mlflow.db'}"
    # log_every=1: the collapse rule reads every step's meta-gradient norm (a window's mean would hide a spike).
    overrides = [f"seed={seed}", f"curriculum.score={SCORES[arm]}", "experiment=groove-vs-lpg", "log_every=1",
                 *plan["validation"]]
    if any(ckpt.glob("*/meta")):
        argv = ["train", "--resume", str(ckpt), "--tracking-uri", uri]
    else:
        argv = ["train", "--preset", plan["preset"], "--checkpoint-dir", str(ckpt), "--tracking-uri", uri]
        for o in overrides:
            argv += ["-o", o]
    with open(d / "train.log", "a") as log:
        code = subprocess.call([sys.executable, "-m", "services.cli", *argv], stdout=log, stderr=subprocess.STDOUT)
    if code != 0:
        raise SystemExit(f"{arm}-{seed}: groove train exited {code}; see {d / 'train.log'}")
    (d / "curves.json").write_text(json.dumps(curves(out, ckpt)))
    (d / "trained.json").write_text(json.dumps({"arm": arm, "seed": seed, "commit": _commit()}))


_COMMIT: list[str] = []


def _commit() -> str:
    """The code the campaign runs (HEAD when it started, with ``+dirty`` for uncommitted
    changes): a campaign must not mix runs of different code."""
    if not _COMMIT:
        here = pathlib.Path(__file__).resolve().parents[1]  # the repository
        try:
            head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=here).stdout.strip()
            dirty = subprocess.run(["git", "status", "--porcelain", "--", "groove_core", "services"],
                                   capture_output=True, text=True, cwd=here).stdout.strip()
            _COMMIT.append(head + ("+dirty" if dirty else ""))
        except OSError:
            _COMMIT.append("unknown")
    return _COMMIT[0]


def curves(out: pathlib.Path, ckpt: pathlib.Path) -> dict:
    """The run's meta-gradient norms and validation IQMs by step, from its MLflow run (kept
    beside the results, so a campaign's summary needs neither the store nor checkpoints)."""
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{out.resolve() / 'mlflow.db'}")
    exp = client.get_experiment_by_name("groove-vs-lpg")
    (run,) = client.search_runs(exp.experiment_id, f"tags.`groove.checkpoint_dir` = '{ckpt.resolve()}'")
    hist = lambda k: sorted((m.step, m.value) for m in client.get_metric_history(run.info.run_id, k))  # noqa: E731
    return {"run_id": run.info.run_id, "grad_norm": hist("meta/grad_norm"), "validation_iqm": hist("validation/gridworld_iqm")}


def requests(job, plan: dict) -> dict:
    from groove_core.evaluation import suites
    from services.metatest import SuiteRequest

    n, seeds, updates = plan["heldout"]
    budget = lambda u: suites.Budget(updates=u, num_envs=job.meta.num_envs, eval_episodes=job.eval_episodes)  # noqa: E731
    layouts, hseeds, hupdates = plan["handcrafted"]
    nm, mseeds, mupdates = plan["mazes"]
    gseeds, gupdates = plan["minatar"]
    return {
        "heldout": SuiteRequest("gridworld", tuple(suites.heldout_name(i) for i in range(n)), seeds, budget(updates),
                                seeds, level_dist=job.levels),
        "handcrafted": SuiteRequest("gridworld", suites.handcrafted_layouts(layouts), hseeds, budget(hupdates), 2),
        "mazes": SuiteRequest("gridworld", tuple(suites.maze_name(i) for i in range(nm)), mseeds, budget(mupdates), 2),
        "minatar": SuiteRequest("minatar", suites.get_suite("minatar").env_names(), gseeds,
                                suites.get_suite("minatar").budget(gupdates), 2),
    }


def evaluate(out: pathlib.Path, arm: str, seed: int, plan: dict) -> None:
    from services import metatest
    from services.metatest.baseline_cache import BaselineCache

    d = run_dir(out, arm, seed)
    todo = [s for s in ("heldout", "handcrafted", "mazes", "minatar") if not (d / f"{s}.json").exists()]
    if not todo:
        return
    source = metatest.load_checkpoint(d / "ckpt", "best")
    from services.config import job as config
    from services import checkpoints

    job = config.from_dict(checkpoints.Checkpointer(d / "ckpt").latest_meta()["config"])
    reqs = requests(job, plan)
    cache = BaselineCache(out / "baselines")
    for name in todo:
        info = {"method": arm, "checkpoint": "best",
                "source": {"arm": arm, "run": f"{arm}-{seed}", "seed": seed, "step": source.step, "run_id": source.run_id}}
        result = metatest.run_metatest([reqs[name]], source.rule, source.eta, metatest.InProcessExecutor(), cache,
                                       reps=500, info=info)[reqs[name].suite]
        result["selected_step"] = source.step
        result["commit"] = _commit()
        metatest.write_json(d / f"{name}.json", result)


def relabel(out: pathlib.Path) -> list[str]:
    """Name each run's arm, run and step in its result files, from the campaign's own record
    (``trained.json``): results written before `evaluate` passed them all said method
    "lpg", so a file alone could not tell GROOVE's runs from LPG's. Idempotent."""
    from services import metatest

    changed = []
    for d in sorted((out / "runs").iterdir()):
        trained = json.loads((d / "trained.json").read_text())
        arm, seed = trained["arm"], trained["seed"]
        curves = json.loads((d / "curves.json").read_text()) if (d / "curves.json").exists() else {}
        for f in sorted(d.glob("*.json")):
            if f.name in ("trained.json", "curves.json"):
                continue
            r = json.loads(f.read_text())
            source = {"arm": arm, "run": f"{arm}-{seed}", "seed": seed, "step": r.get("selected_step"),
                      "run_id": curves.get("run_id"), "train_commit": trained["commit"],
                      "eta_sha256": None, "eta": "not kept: the checkpoint was local and is gone"}
            if r.get("method") != arm or r.get("source") != source:
                r.update(method=arm, checkpoint="best", source=source)
                metatest.write_json(f, r)
                changed.append(str(f))
    return changed


def task_scores(result: dict) -> dict[str, float]:
    """Mean normalised score per task (agent seeds averaged); NaN where not normalisable."""
    out = {}
    for env, e in result["envs"].items():
        s = np.asarray([np.nan if v is None else v for v in e["normalized"]], np.float64)
        out[env] = float(np.mean(s)) if np.isfinite(s).all() else float("nan")
    return out


def collapses(out: pathlib.Path, arm: str, seeds: list[int]) -> int:
    """Runs whose meta-gradient norm exceeded 100 and whose validation IQM then fell by > 0.2."""
    n = 0
    for seed in seeds:
        c = json.loads((run_dir(out, arm, seed) / "curves.json").read_text())
        big = [s for s, v in c["grad_norm"] if v > 100]
        if big:
            before = [v for s, v in c["validation_iqm"] if s <= big[0]]
            after = [v for s, v in c["validation_iqm"] if s > big[0]]
            if before and after and max(before) - min(after) > 0.2:
                n += 1
    return n


def summarise(out: pathlib.Path, arms: dict[str, int]) -> dict:
    from groove_core.evaluation import stats

    report = {"arms": {}}
    for arm, n in arms.items():
        seeds = list(range(n))
        entry = {"seeds": seeds}
        for name in ("heldout", "handcrafted", "mazes", "minatar"):
            rows = [task_scores(json.loads((run_dir(out, arm, s) / f"{name}.json").read_text())) for s in seeds]
            tasks = sorted(rows[0])
            m = np.array([[r[t] for t in tasks] for r in rows])  # runs × tasks
            agg = stats.aggregate(m, reps=2000)
            keep = ~np.isnan(m).any(axis=0)
            per_task = np.nanmean(m[:, keep], axis=0) if keep.any() else np.zeros(0)
            low = np.sort(per_task)[: max(1, per_task.size // 2)] if per_task.size else per_task
            entry[name] = {
                "iqm": agg["iqm"], "iqm_ci": agg["iqm_ci"], "mean": agg["mean"], "mean_ci": agg["mean_ci"],
                "optimality_gap": agg["optimality_gap"], "optimality_gap_ci": agg["optimality_gap_ci"],
                "lower_half_mean": float(low.mean()) if low.size else float("nan"),
                "frac_below_75": float((per_task < 0.75).mean()) if per_task.size else float("nan"),
                "tasks": int(keep.sum()), "dropped_tasks": int((~keep).sum()), "runs": len(seeds),
            }
            if name == "heldout":
                entry["heldout_matrix"] = m.tolist()  # runs × levels, for the distribution figure
            if name == "minatar":
                entry[name]["per_game"] = {t: {"mean": float(np.nanmean(m[:, i])) if np.isfinite(m[:, i]).any()
                                               else float("nan"), "runs": m[:, i].tolist()}
                                           for i, t in enumerate(tasks)}
        entry["collapses"] = collapses(out, arm, seeds)
        report["arms"][arm] = entry
    return report


def figures(report: dict, out: pathlib.Path) -> list[pathlib.Path]:
    from services.metatest import figures as fig_style

    plt = fig_style.pyplot()
    label, color = fig_style.label, fig_style.color
    files = []
    arms = list(report["arms"])
    sets = ("heldout", "handcrafted", "mazes", "minatar")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for k, (metric, title) in enumerate((("iqm", "IQM (higher is better)"), ("optimality_gap", "Optimality gap (lower is better)"))):
        ax = axes[k]
        for j, arm in enumerate(arms):
            vals = [report["arms"][arm][s][metric] for s in sets]
            cis = np.array([report["arms"][arm][s][metric + "_ci"] for s in sets]).T
            x = np.arange(len(sets)) + (j - (len(arms) - 1) / 2) * 0.8 / len(arms)
            ax.errorbar(x, vals, yerr=[np.subtract(vals, cis[0]), np.subtract(cis[1], vals)], fmt="o", capsize=3,
                        label=label(arm), color=color(arm, j))
        ax.set_xticks(range(len(sets)), sets)
        if metric == "iqm":
            fig_style.a2c_line(ax)
        else:
            ax.axhline(0.0, color="grey", lw=0.8, ls="--")
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    files += fig_style.save(fig, out / "groove_vs_lpg_aggregates")

    # The paper's Figure 5: the distribution of A2C-normalised scores on the held-out set,
    # the fraction of (run, task) scores above τ, with 95 % stratified-bootstrap bands.
    from groove_core.evaluation import stats

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    taus = np.linspace(0.0, 1.5, 61)
    for arm in arms:
        m = np.asarray(report["arms"][arm]["heldout_matrix"], np.float64)
        profile, ci = stats.performance_profile(m, taus, reps=1000)
        c = color(arm, arms.index(arm))
        ax.plot(taus, profile, label=label(arm), color=c)
        fig_style.band(ax, taus, ci[0], ci[1], c)
    fig_style.a2c_line(ax, horizontal=False)
    ax.set_xlabel("A2C-normalised score τ")
    ax.set_ylabel("fraction of scores > τ")
    ax.set_title("Held-out levels")
    ax.legend(fontsize=8)
    files += fig_style.save(fig, out / "groove_vs_lpg_heldout_distribution")

    games = list(report["arms"][arms[0]]["minatar"]["per_game"])
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    width = 0.8 / len(arms)
    for j, arm in enumerate(arms):
        per = report["arms"][arm]["minatar"]["per_game"]
        x = np.arange(len(games)) + (j - (len(arms) - 1) / 2) * width
        ax.bar(x, [per[g]["mean"] for g in games], width, label=label(arm), color=color(arm, j))
        for xi, g in zip(x, games):
            ax.plot([xi] * len(per[g]["runs"]), per[g]["runs"], "k.", ms=3)
    fig_style.a2c_line(ax)
    ax.set_xticks(range(len(games)), games)
    ax.set_ylabel("A2C-normalised return (runs as dots)")
    ax.set_title("MinAtar, 1,000 agent updates (the paper: 100k)")
    ax.legend(fontsize=8)
    files += fig_style.save(fig, out / "groove_vs_lpg_minatar")
    return files


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--arms", default=DEFAULT_ARMS)
    p.add_argument("--tiny", action="store_true", help="the whole pipeline at toy sizes")
    p.add_argument("--relabel", action="store_true", help="name the arm, run and step in existing results, and stop")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    if args.relabel:
        print(json.dumps({"relabelled": len(relabel(out))}))
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / ".gitignore").write_text(GITIGNORE)
    os.environ.setdefault("GROOVE_HOME", str(out.resolve() / "home"))
    plan = TINY if args.tiny else FULL
    _commit()  # fixed now: later edits to the checkout must not relabel this campaign's runs
    arms = {a.split(":")[0]: int(a.split(":")[1]) for a in args.arms.split(",")}
    for arm, n in arms.items():
        for seed in range(n):
            train(out, arm, seed, plan)
            evaluate(out, arm, seed, plan)
            print(json.dumps({"done": f"{arm}-{seed}"}), flush=True)
    report = summarise(out, arms)
    (out / "groove_vs_lpg.json").write_text(json.dumps(report, indent=1))
    figures(report, out)
    print(json.dumps({a: {s: report["arms"][a][s]["iqm"] for s in ("heldout", "handcrafted", "mazes", "minatar")}
                      for a in arms}))


# What a campaign directory commits: per run its results and curves, and the summary. The
# checkpoints and the MLflow store stay local; the A2C normalisers (small, costly) are kept (`.gitignore` beside them):
# a finished run is skipped on its committed results alone.
GITIGNORE = "runs/*/ckpt/\nruns/*/train.log\nmlflow.db\nmlartifacts/\nhome/\n*.lock\n"


if __name__ == "__main__":
    main()
