"""`groove compare`: methods side by side, from `groove metatest` results.

    groove compare A B [...] [--labels L1,L2,...] [--suite S] [--normalisation own|optimal]
                   [--tracking-uri URI] [--out FILE.png] [--json FILE]

Each input is a metatest JSON file (one suite's result, or ``--suite all``'s object of
them) or the MLflow run id of a metatest run (its ``metatest/metatest.json`` artifact).
Inputs are grouped into methods by ``--labels`` (one per input) or else by each
result's arm (``source.arm`` where the result names one, else its ``method``). Each input
is one meta-training run. Methods are compared on the tasks every input has and every
method can normalise: a task one method cannot score is dropped for all, and listed.
Scores are each result's own normalisation (A2C's on Grid-World) or, with
``--normalisation optimal`` (Grid-World only), (R − random) / (V* − random), V* the DP optimum.

Prints, per suite, IQM, mean, median and optimality gap with rliable's stratified 95 % CIs
per method (labelled *within-run*: they resample agent seeds within each task, the spread
of one run's evaluation), and on how many tasks each method's mean score beats the
others' (the paper's "39 of 57 games"). When two methods have two or more runs each, the
comparison that matters between arms follows: whole runs resampled (`run_stats`), the
difference's interval, the exact permutation test and Welch's t over per-run IQMs.
Writes a PNG per suite: aggregate intervals above, per-task bars below. When every method
has two or more runs the intervals drawn are the run-level ones, with each run's own
aggregate as a point; otherwise the within-run ones, labelled so.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from groove_core.evaluation.stats import AGGREGATES
from services.cli.common import looks_like_run_id
from services.runtime import paths
from services.runtime.errors import RuntimeFailure, UsageError, check_writable, one_line

TIE = 1e-9
# `services.metatest.results.SCORE_KEYS`'s names, spelt out: importing it here would import
# numpy's and JAX's world for `groove --help` (test_cli checks that it does not).
NORMALISATIONS = ("own", "optimal")
PANEL_TITLES = {"optimality_gap": "optimality gap", "share_below_75": "share of tasks under 0.75"}


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="compare metatest results of several methods (table and PNG)",
                       description="Compare `groove metatest` results of several methods on the tasks they share: "
                       "IQM, mean, median and optimality gap with stratified-bootstrap CIs, and where one beats "
                       "another; with two or more runs per method, intervals over runs and the permutation test "
                       "between them.")
    p.add_argument("inputs", nargs="+", metavar="RESULT", help="metatest JSON files or MLflow run ids")
    p.add_argument("--labels", default=None, metavar="L1,L2,...",
                   help="the method of each input, in order (default: each result's method)")
    p.add_argument("--suite", default=None, choices=("gridworld", "minatar", "atari"),
                   help="compare this suite only (default: every suite the inputs share)")
    p.add_argument("--normalisation", default="own", choices=NORMALISATIONS,
                   help="own: each result's normaliser (A2C on Grid-World); optimal: (R − random) / (V* − random), "
                   "V* the DP optimum (Grid-World only; needs no antagonist, drops no level)")
    p.add_argument("--tracking-uri", default=None, help="MLflow store of run-id inputs")
    p.add_argument("--out", default="compare.png", metavar="FILE.png",
                   help="the figure (several suites: FILE_<suite>.png); default compare.png")
    p.add_argument("--json", default=None, metavar="FILE", help="write the comparison as JSON")
    p.set_defaults(run=run)


# -- inputs -----------------------------------------------------------------------------------


def _suites_of(payload, where: str) -> dict[str, dict]:
    """suite -> result, from a single result or a ``--suite all`` object."""
    if isinstance(payload, dict) and "suite" in payload and "envs" in payload:
        return {payload["suite"]: payload}
    if isinstance(payload, dict) and payload and all(isinstance(v, dict) and "envs" in v for v in payload.values()):
        return {v["suite"]: v for v in payload.values()}
    raise UsageError(f"{where}: not a groove metatest result")


def load_input(ref: str, uri: str | None = None) -> dict[str, dict]:
    path = Path(ref).expanduser()
    if path.is_file():
        try:
            return _suites_of(json.loads(path.read_text()), ref)
        except ValueError:
            raise UsageError(f"{ref}: not valid JSON") from None
    if not looks_like_run_id(ref):
        raise UsageError(f"{ref}: no such file (and not an MLflow run id)")
    from services import tracking

    uri = uri or paths.default_tracking_uri()
    client = tracking.connect(uri)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            local = client.download_artifacts(ref, "metatest/metatest.json", tmp)
            payload = json.loads(Path(local).read_text())
    except Exception as e:
        raise UsageError(f"{ref}: no metatest result in MLflow run ({one_line(e, 160)})") from None
    return _suites_of(payload, ref)


def arm_of(result: dict, i: int = 0) -> str:
    """The arm a result belongs to: what its source names, else its method."""
    return str((result.get("source") or {}).get("arm") or result.get("method") or f"input{i}")


def group(inputs: list[dict[str, dict]], labels: list[str] | None) -> dict[str, dict[str, list[dict]]]:
    """suite -> method -> results (in input order)."""
    out: dict[str, dict[str, list[dict]]] = {}
    for i, per_suite in enumerate(inputs):
        for suite, result in per_suite.items():
            method = labels[i] if labels else arm_of(result, i)
            out.setdefault(suite, {}).setdefault(method, []).append(result)
    return out


# -- the comparison -------------------------------------------------------------------------


def _scores(result: dict, tasks: list[str], normalisation: str) -> np.ndarray:
    from services.metatest import SCORE_KEYS, score_matrix

    try:
        return score_matrix(result, tasks, SCORE_KEYS[normalisation])
    except KeyError:
        where = result.get("checkpoint") or result.get("method")
        raise UsageError(f"--normalisation {normalisation}: the {result['suite']} result of {where} has no such "
                         "scores (only Grid-World results carry the optimal normalisation)") from None


def compare_suite(methods: dict[str, list[dict]], reps: int = 2000, normalisation: str = "own") -> dict:
    """Aggregates per method over the tasks all inputs share and all methods normalise;
    per-task mean scores; pairwise task wins; with two or more runs in every method, each
    method's run-level aggregates (``run_level``) and, for two methods, the test between them."""
    from groove_core.evaluation import run_stats, stats

    results = [r for rs in methods.values() for r in rs]
    common = [t for t in results[0]["envs"] if all(t in r["envs"] for r in results)]
    if not common:
        raise UsageError(f"suite {results[0]['suite']}: the inputs share no environment")
    per_input = {m: [_scores(r, common, normalisation) for r in rs] for m, rs in methods.items()}  # [seeds, tasks]
    matrices = {m: np.concatenate(mats, axis=0) for m, mats in per_input.items()}
    keep = np.ones(len(common), bool)
    for mat in matrices.values():
        keep &= ~np.any(np.isnan(mat), axis=0)
    tasks = [t for t, k in zip(common, keep) if k]
    if not tasks:
        raise UsageError(f"suite {results[0]['suite']}: no shared environment can be normalised for every method")
    out = {"suite": results[0]["suite"],
           "normalizer": "optimal" if normalisation == "optimal" else results[0].get("normalizer"), "tasks": tasks,
           "dropped_tasks": [t for t, k in zip(common, keep) if not k], "methods": {}, "wins": {}}
    for m, mat in matrices.items():
        mat = mat[:, keep]
        agg = stats.aggregate(mat, reps=reps)
        out["methods"][m] = {
            "runs": len(methods[m]),
            "seeds": int(mat.shape[0]),
            **{k: agg[k] for k in AGGREGATES},
            **{k + "_ci": agg[k + "_ci"] for k in AGGREGATES},
            "per_task": mat.mean(axis=0).tolist(),
            "per_task_se": (mat.std(axis=0, ddof=1) / np.sqrt(mat.shape[0])).tolist() if mat.shape[0] > 1
            else [0.0] * mat.shape[1],
        }
    names = list(matrices)
    for a in names:
        for b in names:
            if a == b:
                continue
            pa, pb = np.array(out["methods"][a]["per_task"]), np.array(out["methods"][b]["per_task"])
            out["wins"][f"{a} vs {b}"] = {"wins": int(np.sum(pa > pb + TIE)),
                                          "ties": int(np.sum(np.abs(pa - pb) <= TIE)), "of": len(tasks)}
    if all(len(rs) >= 2 for rs in methods.values()):
        # [runs, tasks]: each input (one run) with its agent seeds averaged per task.
        rows = {m: np.stack([np.nanmean(x[:, keep], axis=0) for x in mats]) for m, mats in per_input.items()}
        if len(names) == 2:
            out["between_runs"] = {"arms": names, **run_stats.compare(rows[names[0]], rows[names[1]])}
            out["run_level"] = dict(zip(names, (out["between_runs"]["a"], out["between_runs"]["b"])))
        else:
            out["run_level"] = {m: run_stats.run_bootstrap(rows[m]) for m in names}
    settings = {(r.get("updates"), r.get("num_envs"), r.get("eval_episodes")) for r in results}
    out["mixed_budgets"] = len(settings) > 1
    return out


def format_comparison(c: dict) -> str:
    width = max(8, *(len(m) for m in c["methods"]))

    def cell(m, k):
        v, ci = c["methods"][m][k], c["methods"][m][k + "_ci"]
        if not math.isfinite(v):
            return f"{'—':>24}"
        if c["methods"][m]["seeds"] < 2:  # one seed resampled is itself: no interval
            return f"{v:6.3f} n/a (1 seed)"
        return f"{v:6.3f} [{ci[0]:6.3f}, {ci[1]:6.3f}]"

    head = f"{'method':<{width}} {'runs':>4} {'seeds':>5}  " + "  ".join(f"{k:<24}" for k in AGGREGATES)
    lines = [f"{c['suite']}, {_score_label(c)}: {len(c['tasks'])} tasks (95% stratified-bootstrap CIs: the spread "
             "within runs)", head,
             "-" * len(head)]
    for m, v in c["methods"].items():
        cells = "  ".join(f"{cell(m, k):<24}" for k in AGGREGATES)
        lines.append(f"{m:<{width}} {v['runs']:>4} {v['seeds']:>5}  {cells}")
    for pair, w in c["wins"].items():
        a, b = pair.split(" vs ")
        lines.append(f"{a} beats {b} on {w['wins']} of {w['of']} tasks (ties {w['ties']})")
    if c["dropped_tasks"]:
        lines.append(f"left out (not normalisable for every method): {', '.join(c['dropped_tasks'])}")
    if "between_runs" in c:
        lines += _format_between_runs(c["between_runs"])
    return "\n".join(lines)


def _format_between_runs(r: dict) -> list[str]:
    a, b = r["arms"]
    ci = lambda x: f"[{x[0]:.3f}, {x[1]:.3f}]" if x else "n/a"  # noqa: E731
    d = r["difference"]["iqm"]
    return [f"between runs ({r['a']['runs']} against {r['b']['runs']}; whole runs resampled, 95% CIs):",
            f"  IQM {a} {r['a']['iqm']:.3f} {ci(r['a']['iqm_ci'])}, {b} {r['b']['iqm']:.3f} {ci(r['b']['iqm_ci'])}",
            f"  difference {d['value']:+.3f} {ci(d['ci'])}; one-sided permutation p = {d['permutation']['p']:.4f} "
            f"({'exact' if d['permutation']['exact'] else 'Monte Carlo'}, {d['permutation']['permutations']} splits), "
            f"Welch p = {d['welch']['p']:.4f}"]


def _score_label(c: dict) -> str:
    return {"optimal": "optimal-normalised", "a2c": "A2C-normalised"}.get(c.get("normalizer"),
                                                                         f"{c.get('normalizer')}-normalised")


def _interval_panels(c: dict) -> tuple[tuple[str, ...], dict, str]:
    """What the top row draws: the run-level aggregates, intervals and per-run points when
    every method has runs to resample (the spread between meta-training seeds), else the
    within-run (stratified) ones; with the title's note on which."""
    from groove_core.evaluation import run_stats

    if "run_level" in c:
        return run_stats.AGGREGATES, c["run_level"], "95% CI over runs; dots: each run"
    return AGGREGATES, c["methods"], "95% CI within runs"


def plot_comparison(c: dict, path: Path) -> Path:
    """The aggregates with their CIs, and the per-task scores; PNG (150 dpi) and SVG."""
    from services.metatest import figures

    plt = figures.pyplot()
    methods = list(c["methods"])
    n_tasks = len(c["tasks"])
    names, values, note = _interval_panels(c)
    fig = plt.figure(figsize=(max(10, 0.25 * n_tasks * len(methods) + 2), 6.5))
    grid = fig.add_gridspec(2, len(names), height_ratios=[1, 1.3])
    for j, k in enumerate(names):
        ax = fig.add_subplot(grid[0, j])
        for i, m in enumerate(methods):
            v, ci = values[m][k], values[m][k + "_ci"]
            if ci is not None and all(math.isfinite(x) for x in ci):
                ax.barh(i, ci[1] - ci[0], left=ci[0], height=0.6, color=figures.color(m, i), alpha=0.45)
            ax.plot([v, v], [i - 0.3, i + 0.3], color="k", lw=1.5)
            points = values[m].get(k + "_per_run")
            if points:
                ax.scatter(points, np.full(len(points), i), s=14, color=figures.color(m, i), edgecolor="k",
                           linewidth=0.5, zorder=3)
        ax.set_yticks(range(len(methods)), [figures.label(m) for m in methods] if j == 0 else [""] * len(methods))
        ax.set_title(f"{PANEL_TITLES.get(k, k.replace('_', ' '))} ({note})", fontsize=9)
        ax.tick_params(labelsize=8)
    ax = fig.add_subplot(grid[1, :])
    width = 0.8 / len(methods)
    x = np.arange(n_tasks)
    for i, m in enumerate(methods):
        v = c["methods"][m]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, v["per_task"], width, yerr=v["per_task_se"],
               label=figures.label(m), color=figures.color(m, i), alpha=0.85, error_kw={"lw": 0.6})
    if c.get("normalizer") == "a2c":
        figures.a2c_line(ax)
    ax.set_xticks(x, c["tasks"], rotation=90, fontsize=7 if n_tasks > 20 else 9)
    ax.set_ylabel(f"{_score_label(c)} score (mean ± se over seeds)")
    ax.legend(fontsize=8)
    title = f"{c['suite']}: {' vs '.join(figures.label(m) for m in methods)} over {n_tasks} tasks, {_score_label(c)}"
    if "between_runs" in c:
        a, b = c["between_runs"]["arms"]
        d = c["between_runs"]["difference"]["iqm"]
        ci = f" [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}]" if d["ci"] else ""
        title += (f"\nIQM {figures.label(a)} − {figures.label(b)} {d['value']:+.3f}{ci} over runs; "
                  f"one-sided permutation p = {d['permutation']['p']:.3f}")
    fig.suptitle(title, fontsize=11)
    return figures.save(fig, path)[0]


# -- the command --------------------------------------------------------------------------------


def run(args) -> int:
    # A missing file first: it is the mistake to mend, whatever else is wrong.
    for ref in args.inputs:
        if not Path(ref).expanduser().exists() and not looks_like_run_id(ref):
            raise UsageError(f"{ref}: no such file (and not an MLflow run id)")
    if len(args.inputs) < 2:
        raise UsageError("compare needs at least two results")
    labels = None
    if args.labels is not None:
        labels = [x.strip() for x in args.labels.split(",")]
        if len(labels) != len(args.inputs) or not all(labels):
            raise UsageError(f"--labels: {len(labels)} labels for {len(args.inputs)} inputs; give one per input")
    out_png = check_writable("--out", args.out)
    out_json = check_writable("--json", args.json) if args.json else None
    grouped = group([load_input(ref, args.tracking_uri) for ref in args.inputs], labels)
    if args.suite is not None:
        grouped = {k: v for k, v in grouped.items() if k == args.suite}
    grouped = {s: m for s, m in grouped.items() if len(m) >= 2}
    if not grouped:
        raise UsageError("no suite has results of two or more methods to compare (see --labels)")
    comparisons = {}
    for suite, methods in grouped.items():
        c = compare_suite(methods, normalisation=args.normalisation)
        comparisons[suite] = c
        png = out_png if len(grouped) == 1 else out_png.with_name(f"{out_png.stem}_{suite}{out_png.suffix or '.png'}")
        try:
            plot_comparison(c, png)
        except OSError as e:
            raise RuntimeFailure(f"could not write {png}: {e.strerror or e}") from None
        if c["mixed_budgets"]:
            print(f"groove: warning: {suite} results were run with different budgets; scores may not be comparable",
                  file=sys.stderr)
        print(format_comparison(c))
        print(f"figure: {png}\n")
    if out_json is not None:
        from services.metatest import json_safe, write_json

        write_json(out_json, json_safe(comparisons))
    return 0
