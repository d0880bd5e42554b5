"""The confirmation's statistics, as docs/preregistration.md fixed them, from committed files only.

    python experiments/confirmation_report.py --confirm DIR --first DIR --out FILE.json [--figure FILE]

``--confirm``: the confirmation's directory (``runs/<arm>-<seed>/<set>.<which>.json``);
``--first``: the first campaign's (``runs/<arm>-<seed>/<set>.json``, seeds 0–2: pooled with the
confirmation's runs on the 16 old mazes only, and read again over runs on each of its own sets,
under ``first_campaign``). For every set, checkpoint and normalisation: the tasks kept and dropped
(a task any run cannot score is dropped for all), each arm's per-run scores, run-level
bootstrap intervals, the difference's interval, the exact permutation test and Welch's t
over per-run IQMs (`run_stats.compare`), and rliable's stratified interval per arm,
labelled as the spread within runs. Then the primary test and its outcome by the rules
written before the data. Runs still missing are reported as such: the outcome is then
"incomplete".
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess

import numpy as np

from groove_core.evaluation import run_stats, stats, suites

ARMS = ("groove", "lpg")
CONFIRM_SEEDS = (3, 4, 5, 6, 7)
PRIMARY = ("mazes64", "best", "optimal")
ALPHA = 0.05
SETS = ("mazes64", "mazes16", "heldout", "openmaze64", "maze7_64", "maze150_64")
NORMALISATIONS = ("optimal", "a2c")
TWO_SIDED = {"heldout"}  # the paper claims GROOVE ahead, the first campaign saw LPG ahead
FIRST_SEEDS = (0, 1, 2)
# The first campaign's sets and each test's direction: the mazes' was the hypothesis; on the
# others the first campaign saw LPG level or ahead, so both ways.
FIRST_SETS = {"mazes": "greater", "heldout": "two-sided", "handcrafted": "two-sided", "minatar": "two-sided"}


def task_vector(result: dict, norm: str) -> dict[str, float]:
    """Per task, the agent seeds' mean return, normalised (NaN where it cannot be)."""
    out = {}
    for name, e in result["envs"].items():
        r = float(np.mean(e["returns"]))
        rand = e.get("random_return")
        if rand is None:
            out[name] = float("nan")
        elif norm == "a2c":
            out[name] = float(stats.a2c_normalized(r, e["a2c_return"], rand))
        else:
            v_star = e.get("optimal_return")
            v_star = suites.optimal_return(name) if v_star is None else v_star  # first-campaign files lack it
            out[name] = float(stats.optimal_normalized(r, v_star, rand))
    return out


def load_runs(confirm: pathlib.Path, first: pathlib.Path | None, set_name: str, which: str,
              pooled: bool) -> dict[str, dict[str, dict]]:
    """arm -> run name -> result, for the runs that have this set scored."""
    out = read_runs(confirm, CONFIRM_SEEDS, f"{set_name}.{which}.json")
    if pooled and first is not None:
        for arm, runs in read_runs(first, FIRST_SEEDS, "mazes.json").items():
            out[arm].update(runs)
    return out


def read_runs(root: pathlib.Path, seeds, filename: str) -> dict[str, dict[str, dict]]:
    """arm -> run name -> ``root/runs/<arm>-<seed>/<filename>``, for the runs that have it."""
    out: dict[str, dict[str, dict]] = {a: {} for a in ARMS}
    for arm in ARMS:
        for seed in seeds:
            f = root / "runs" / f"{arm}-{seed}" / filename
            if f.exists():
                out[arm][f"{arm}-{seed}"] = json.loads(f.read_text())
    return out


def analyse(runs: dict[str, dict[str, dict]], norm: str, alternative: str) -> dict | None:
    if any(len(runs[a]) == 0 for a in ARMS):
        return None
    vectors = {a: [task_vector(r, norm) for r in runs[a].values()] for a in ARMS}
    tasks = [t for t in next(iter(runs["groove"].values()))["envs"] if all(t in v for a in ARMS for v in vectors[a])]
    matrices = {a: np.array([[v[t] for t in tasks] for v in vectors[a]]) for a in ARMS}
    kept, kept_tasks, dropped = run_stats.common_tasks(matrices, tasks)
    out = {"runs": {a: list(runs[a]) for a in ARMS}, "tasks": len(kept_tasks), "dropped_tasks": dropped,
           "alternative": alternative,
           "within_run_stratified": {a: {k: v for k, v in stats.aggregate(kept[a], reps=1000).items()
                                         if k.startswith(("iqm", "mean"))} for a in ARMS}}
    if all(len(runs[a]) >= 1 for a in ARMS) and kept_tasks:
        out.update(run_stats.compare(kept["groove"], kept["lpg"], alternative=alternative))
    return out


def outcome(report: dict) -> dict:
    set_name, which, norm = PRIMARY
    entry = report["sets"].get(f"{set_name}.{which}", {}).get(norm)
    counts = {a: len(entry["runs"][a]) if entry else 0 for a in ARMS}
    if not entry or min(counts.values()) < len(CONFIRM_SEEDS):
        return {"outcome": "incomplete", "runs": counts}
    d = entry["difference"]["iqm"]
    p = d["permutation"]["p"]
    verdict = "confirmed" if p <= ALPHA else "refuted" if d["value"] <= 0 else "inconclusive"
    return {"outcome": verdict, "runs": counts, "difference": d["value"], "p": p, "alpha": ALPHA}


def preregistration_commit() -> str | None:
    here = pathlib.Path(__file__).resolve().parents[1]
    r = subprocess.run(["git", "log", "--format=%H", "--diff-filter=A", "--", "docs/preregistration.md"],
                       capture_output=True, text=True, cwd=here)
    return r.stdout.split()[-1] if r.returncode == 0 and r.stdout.split() else None


def build(confirm: pathlib.Path, first: pathlib.Path | None) -> dict:
    report = {"preregistration": preregistration_commit(), "primary": dict(zip(("set", "checkpoint", "norm"), PRIMARY)),
              "sets": {}}
    for set_name in SETS:
        for which in ("best", "latest"):
            runs = load_runs(confirm, first, set_name, which, pooled=False)
            alt = "two-sided" if set_name in TWO_SIDED else "greater"
            entry = {n: analyse(runs, n, alt) for n in NORMALISATIONS}
            if any(entry.values()):
                report["sets"][f"{set_name}.{which}"] = entry
    pooled = load_runs(confirm, first, "mazes16", "best", pooled=True)
    report["sets"]["mazes16.best.pooled_0-7"] = {n: analyse(pooled, n, "greater") for n in NORMALISATIONS}
    if first is not None:
        report["first_campaign"] = first_campaign(first)
    report.update(outcome(report))
    return report


def first_campaign(first: pathlib.Path) -> dict:
    """Seeds 0–2 read again over runs, on that campaign's own sets (its files' η are gone, so
    these are all it has): the same statistics, both normalisations where a DP optimum exists
    (MinAtar has none)."""
    out = {"seeds": list(FIRST_SEEDS), "sets": {}}
    for set_name, alt in FIRST_SETS.items():
        runs = read_runs(first, FIRST_SEEDS, f"{set_name}.json")
        norms = ("a2c",) if set_name == "minatar" else NORMALISATIONS
        out["sets"][set_name] = {n: analyse(runs, n, alt) for n in norms}
    return out


def figure(report: dict, path: pathlib.Path) -> list[pathlib.Path]:
    """Per set (best η, primary normalisation): every run's IQM as a point, each arm's
    run-level 95 % interval as a bar."""
    from services.metatest import figures as style

    plt = style.pyplot()
    keys = [k for k in report["sets"] if k.endswith(".best") or k.endswith("pooled_0-7")]
    fig, ax = plt.subplots(figsize=(1.4 * len(keys) + 2, 3.8))
    for i, key in enumerate(keys):
        entry = report["sets"][key][PRIMARY[2]]
        if not entry or "a" not in entry:
            continue
        for j, (arm, side) in enumerate(zip(ARMS, ("a", "b"))):
            x = i + (j - 0.5) * 0.35
            pts = entry[side]["iqm_per_run"]
            ax.plot([x] * len(pts), pts, "o", ms=4, color=style.color(arm, j), alpha=0.8,
                    label=style.label(arm) if i == 0 else None)
            if entry[side]["iqm_ci"]:
                ax.vlines(x + 0.08, *entry[side]["iqm_ci"], color=style.color(arm, j), lw=3, alpha=0.5)
    ax.set_xticks(range(len(keys)), [k.replace(".best", "") for k in keys], rotation=20, fontsize=8)
    ax.set_ylabel("per-run IQM, optimal-normalised")
    ax.set_title("GROOVE vs LPG: runs as points, bars = 95 % CI over runs", fontsize=10)
    ax.legend(fontsize=8)
    return style.save(fig, path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--confirm", required=True, type=pathlib.Path)
    p.add_argument("--first", type=pathlib.Path, default=None)
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--figure", type=pathlib.Path, default=None)
    args = p.parse_args(argv)
    report = build(args.confirm, args.first)
    from services.metatest import json_safe, write_json

    write_json(args.out, json_safe(report))
    if args.figure:
        figure(report, args.figure)
    print(json.dumps({k: report[k] for k in ("outcome", "runs")}))


if __name__ == "__main__":
    main()
