"""Issue 20 §5's fidelity arms against the confirmation's GROOVE, over runs, from committed files.

    python experiments/fidelity_report.py --control groove=docs/results/groove_vs_lpg/confirm \
        --arm groove_cap160=docs/results/groove_vs_lpg/fidelity [--arm pvl=DIR ...] --out FILE.json

Each ``DIR`` holds ``runs/<arm>-<seed>/<set>.best.json`` (experiments/confirmation.py's
layout). Scores are optimal-normalised, (R − R_random)/(V* − R_random), the pre-registered
primary normalisation: it needs no antagonist, so arms trained and scored by different
commits compare as long as their agents' returns are scored alike (A2C's normalisers
differ between those commits; `docs/results.md` says how that was checked). For every arm
and set against the control:

- ``per_run``: each run's IQM over the tasks both arms score;
- ``paired``: the seeds both arms trained, each difference arm − control, and the exact
  sign-flip permutation test over them (two-sided: a fidelity change may go either way;
  with n pairs its p cannot go below 2/2^n);
- ``unpaired``: the arm's runs against every control run, resampled as runs
  (`run_stats.compare`, two-sided): the exact permutation test over runs, Welch's t and
  the run-level bootstrap interval of the difference.

Sets no arm run has scored yet are left out; a run with a set missing is left out of it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re

import numpy as np

from groove_core.evaluation import run_stats

from services.campaign.report import task_vector

SETS = ("mazes64", "mazes16", "heldout")
NORM = "optimal"


def load(root: pathlib.Path, arm: str, set_name: str) -> dict[int, dict]:
    """seed -> result of ``arm``'s runs under ``root`` that have ``set_name`` scored (best η)."""
    out = {}
    for d in sorted((root / "runs").glob(f"{arm}-*")):
        m = re.fullmatch(rf"{re.escape(arm)}-(\d+)", d.name)
        f = d / f"{set_name}.best.json"
        if m and f.exists():
            out[int(m.group(1))] = json.loads(f.read_text())
    return out


def matrices(arm: dict[int, dict], control: dict[int, dict]):
    """[runs, tasks] of each side over the tasks every run of both scores, and what was dropped."""
    # Rows in seed order, as `compare` labels them.
    vectors = {side: {s: task_vector(runs[s], NORM) for s in sorted(runs)} for side, runs in (("arm", arm),
                                                                                            ("control", control))}
    tasks = sorted(set.intersection(*(set(v) for side in vectors.values() for v in side.values())))
    m = {side: np.array([[v[t] for t in tasks] for v in side_v.values()]) for side, side_v in vectors.items()}
    kept, kept_tasks, dropped = run_stats.common_tasks(m, tasks)
    return kept, kept_tasks, dropped


def paired(a: dict[int, float], c: dict[int, float]) -> dict | None:
    seeds = sorted(set(a) & set(c))
    if not seeds:
        return None
    d = np.array([a[s] - c[s] for s in seeds])
    out = {"seeds": seeds, "differences": d.tolist(), "mean_difference": float(d.mean())}
    if len(seeds) >= 2:
        test = run_stats.paired_permutation_p(d, "two-sided")
        out["sign_flip_p"], out["smallest_possible_p"] = test["p"], test["smallest_possible_p"]
    return out


def compare(arm: dict[int, dict], control: dict[int, dict]) -> dict:
    kept, tasks, dropped = matrices(arm, control)
    per_run = {side: dict(zip(sorted(runs), run_stats.per_run(kept[side], "iqm").tolist()))
               for side, runs in (("arm", arm), ("control", control))}
    out = {"tasks": len(tasks), "dropped_tasks": dropped, "per_run_iqm": per_run,
           "paired": paired(per_run["arm"], per_run["control"])}
    if len(arm) >= 2:
        out["unpaired"] = run_stats.compare(kept["arm"], kept["control"], alternative="two-sided")
    return out


def build(control: tuple[str, pathlib.Path], arms: list[tuple[str, pathlib.Path]]) -> dict:
    c_name, c_root = control
    report = {"control": {"arm": c_name, "dir": str(c_root)}, "normalisation": NORM, "arms": {}}
    for name, root in arms:
        sets = {}
        for set_name in SETS:
            a, c = load(root, name, set_name), load(c_root, c_name, set_name)
            if a and c:
                sets[set_name] = compare(a, c)
        report["arms"][name] = {"dir": str(root), "sets": sets}
    return report


def parse_pair(text: str) -> tuple[str, pathlib.Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=DIR")
    if not (pathlib.Path(path) / "runs").is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: {path} has no runs/ directory")
    return name, pathlib.Path(path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--control", required=True, type=parse_pair, help="NAME=DIR of the control arm's runs")
    p.add_argument("--arm", required=True, action="append", type=parse_pair, help="NAME=DIR (repeatable)")
    p.add_argument("--out", required=True, type=pathlib.Path)
    args = p.parse_args(argv)
    report = build(args.control, args.arm)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    for name, entry in report["arms"].items():
        for set_name, s in entry["sets"].items():
            pr = s["paired"] or {}
            print(json.dumps({"arm": name, "set": set_name, "runs": len(s["per_run_iqm"]["arm"]),
                              "arm_mean_iqm": float(np.mean(list(s["per_run_iqm"]["arm"].values()))),
                              "control_mean_iqm": float(np.mean(list(s["per_run_iqm"]["control"].values()))),
                              "paired_mean_difference": pr.get("mean_difference"), "sign_flip_p": pr.get("sign_flip_p"),
                              "unpaired_p": s.get("unpaired", {}).get("difference", {}).get("iqm", {})
                              .get("permutation", {}).get("p")}))


if __name__ == "__main__":
    main()
