"""The result JSON of a suite: per environment the seeds' returns and normalised scores,
the aggregate with its confidence intervals; and its table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from groove_core.evaluation import stats, suites
from groove_core.envs.atari_scores import reference_scores
from groove_core.evaluation.suites import Baseline, EnvOutcome
from services.metatest.baseline_cache import as_array
from services.metatest.plan import AGGREGATE_KEYS, PROFILE_TAUS, SuiteRequest

# -- the result -------------------------------------------------------------------------------


def _nanmean_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    count = np.isfinite(x).sum(axis=0)
    total = np.where(np.isfinite(x), x, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def suite_result(req: SuiteRequest, outcomes: dict[str, EnvOutcome], baselines: dict[str, Baseline], *,
                 checkpoint: str | None = None, method: str = "lpg", source: dict | None = None,
                 reps: int = 2000) -> dict:
    """The JSON of one suite: per environment the seeds' returns, normalised scores and the
    mean learning curve; the aggregate (IQM, mean, median, optimality gap, 95 % stratified
    bootstrap CIs over seeds and environments). Environments that cannot be normalised
    (`stats.a2c_normalisable`) are listed in ``dropped_envs`` and left out of it."""
    spec = suites.get_suite(req.suite)
    envs, scores = {}, {}
    for name in req.envs:
        o = outcomes[name]
        b = baselines.get(name)
        v_star = suites.optimal_return(name, req.level_dist) if req.suite == "gridworld" else None
        norm = suites.normalize(req.suite, name, o.returns, b, v_star)
        scores[name] = norm
        points = o.curves.shape[1]
        entry = {
            "returns": o.returns.tolist(),
            "normalized": norm.tolist(),
            "curve": _nanmean_rows(o.curves).tolist(),
            "curve_updates": [int(round((i + 1) * o.updates / points)) for i in range(points)],
            "updates": o.updates,
        }
        if b is not None:
            entry["a2c_return"], entry["random_return"] = b.a2c_return, b.random_return
        if v_star is not None:
            # The antagonist-free normalisation beside A2C's: (R − R_random) / (V* − R_random).
            entry["optimal_return"] = v_star
            if b is not None:
                entry["normalized_optimal"] = stats.optimal_normalized(o.returns, entry["optimal_return"],
                                                                       b.random_return).tolist()
        envs[name] = entry
    matrix = np.stack([scores[n] for n in req.envs], axis=1)  # [seeds, envs]
    agg = stats.aggregate(matrix, reps=reps)
    kept = ~np.any(np.isnan(matrix), axis=0)
    result = {
        "suite": req.suite,
        "checkpoint": checkpoint,
        "method": method,
        "envs": envs,
        "aggregate": {k: agg[k] for k in AGGREGATE_KEYS},
        "normalizer": spec.normalizer,
        "seeds": req.seeds,
        "updates": req.budget.updates,
        "num_envs": req.budget.num_envs,
        "rollout_len": req.budget.rollout_len,
        "eval_episodes": req.budget.eval_episodes,
        "baseline_seeds": req.baseline_seeds if spec.normalizer == "a2c" else 0,
        "num_tasks": agg["num_tasks"],
        "dropped_envs": [n for n, k in zip(req.envs, kept) if not k],
        "source": source or {},
    }
    if req.suite == "gridworld":
        result["fraction_below_75"] = suites.fraction_below(scores, 0.75)
        spread = suites.layout_spread(scores)
        if spread:
            result["handcrafted_layouts"] = spread
    if kept.any():
        profile, ci = stats.performance_profile(matrix, PROFILE_TAUS, reps=min(reps, 500))
        result["performance_profile"] = {"taus": PROFILE_TAUS.tolist(), "profile": np.asarray(profile).tolist(),
                                         "ci": np.asarray(ci).tolist()}
    return json_safe(result)


def json_safe(x):
    """NaN and ±inf become null (JSON has no NaN); numpy scalars become Python numbers."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    return x


# The normalisations a result carries per seed: its own (``result["normalizer"]``: A2C's on
# Grid-World) and, on Grid-World only, (R − random) / (V* − random) with V* the DP optimum,
# which needs no antagonist and so drops no level.
SCORE_KEYS = {"own": "normalized", "optimal": "normalized_optimal"}


def score_matrix(result: dict, envs: list[str] | None = None, key: str = "normalized") -> np.ndarray:
    """``[seeds, envs]`` normalised scores of a result (null → NaN), from each env's ``key``
    (`SCORE_KEYS`); KeyError names an env that lacks it."""
    names = envs if envs is not None else list(result["envs"])
    cols = [as_array(result["envs"][n][key]) for n in names]
    return np.stack(cols, axis=1)


def write_json(path: str | Path, payload: dict) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    tmp.replace(path)

# -- presentation -------------------------------------------------------------------------------


def _fmt(v, width=8) -> str:
    return f"{v:{width}.3f}" if v is not None and math.isfinite(v) else f"{'—':>{width}}"


def format_table(result: dict) -> str:
    """Per environment: mean return over seeds (± standard error), the normaliser and the
    mean normalised score; then the aggregate with its confidence intervals."""
    a2c = result["normalizer"] == "a2c"
    width = max(12, *(len(n) for n in result["envs"]))
    head = f"{'env':<{width}} {'return':>8} {'± se':>7} {'A2C' if a2c else 'random':>8} {'score':>8}"
    lines = [f"{result['suite']} — {result['method']} ({result['seeds']} seeds, "
             f"{'A2C' if a2c else 'human'}-normalised)", head, "-" * len(head)]
    for name, e in result["envs"].items():
        r = as_array(e["returns"])
        se = float(np.std(r, ddof=1) / np.sqrt(r.size)) if r.size > 1 else float("nan")
        if a2c:
            ref = e.get("a2c_return")
        else:
            ref = reference_scores()[name].random
        norm = as_array(e["normalized"])
        score = float(np.mean(norm)) if np.all(np.isfinite(norm)) else None
        lines.append(f"{name:<{width}} {_fmt(float(np.mean(r)))} {_fmt(se, 7)} {_fmt(ref)} {_fmt(score)}")
    agg = result["aggregate"]
    lines.append("-" * len(head))
    for k in ("iqm", "mean", "median", "optimality_gap"):
        ci = agg.get(k + "_ci")
        ci_text = f"  95% CI [{_fmt(ci[0], 0)}, {_fmt(ci[1], 0)}]" if ci else ""
        if ci and result["seeds"] < 2:
            # Resampling one seed gives that seed back: a zero-width interval reads as certainty.
            ci_text = "  95% CI n/a (1 seed)"
        lines.append(f"{k:<15} {_fmt(agg[k], 0)}{ci_text}")
    lines.append(f"tasks: {result['num_tasks']} of {len(result['envs'])}"
                 + (f" (not normalisable: {', '.join(result['dropped_envs'])})" if result["dropped_envs"] else ""))
    if "fraction_below_75" in result:
        f = result["fraction_below_75"]
        lines.append(f"levels under 75% of A2C: {f['count']} of {f['of']} ({_fmt(f['fraction'], 0)})")
    return "\n".join(lines)
