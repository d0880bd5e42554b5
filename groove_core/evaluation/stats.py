"""Aggregate statistics over (run, task) score matrices, with rliable.

Scores are normalised returns in a matrix ``[num_runs, num_tasks]`` (runs = agent seeds,
or meta-training seeds × agent seeds; tasks = levels or games). Confidence intervals are
rliable's stratified bootstrap: runs are resampled *within* each task, so every task keeps
its weight, as in Agarwal et al. (2021). Host-side numpy; no JAX needed.
"""

from __future__ import annotations

import contextlib
import warnings

import numpy as np

# rliable is imported where it is used: the meta-training path (a2c_normalized) must run
# where it is not installed, e.g. the GPU image of benchmarks/device_check.sh.
AGGREGATES = ("iqm", "mean", "median", "optimality_gap")


def _aggregate_fns():
    from rliable import metrics

    return {
        "iqm": metrics.aggregate_iqm,
        "mean": metrics.aggregate_mean,
        "median": metrics.aggregate_median,
        "optimality_gap": metrics.aggregate_optimality_gap,
    }


@contextlib.contextmanager
def _seeded_global_rng(seed: int):
    """rliable 1.2's StratifiedBootstrap draws its resamples from numpy's *global* RNG
    (its ``random_state`` argument is not used for them), so seed that RNG for the call
    and restore it afterwards: CIs become a function of ``seed`` and nothing else leaks."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


# A level is A2C-normalisable when A2C beats the random policy by more than this share of
# the random-to-optimal gap (where the optimum V* is known, as on Grid-World; else by more
# than `MIN_GAP`). Below it the denominator is noise: a level where A2C barely moved off
# random (0.000 against −0.008 on `sparse@4`, whose optimum is 1) turned a return under
# random's into a score of −4 that set a figure's axis, while a level with A2C at exactly
# random's was dropped. One rule, here, for training's metric, validation, `groove
# metatest` and every experiment that scores through them.
MIN_A2C_SHARE = 0.05
MIN_GAP = 1e-6


def a2c_normalisable(a2c_return, random_return, optimal_return=None):
    """Where (R − R_random) / (R_A2C − R_random) is defined (see `MIN_A2C_SHARE`). Broadcasts."""
    a2c_return, random_return = np.asarray(a2c_return, np.float64), np.asarray(random_return, np.float64)
    need = MIN_GAP
    if optimal_return is not None:
        span = np.asarray(optimal_return, np.float64) - random_return
        need = np.maximum(MIN_GAP, MIN_A2C_SHARE * np.where(np.isfinite(span), span, 0.0))
    return (a2c_return - random_return) > need


def a2c_normalized(returns, a2c_return, random_return, optimal_return=None):
    """(R − R_random) / (R_A2C − R_random), NaN where the level is not `a2c_normalisable`.

    Broadcasts; ``optimal_return`` (V*, where known) sets the margin A2C must beat random
    by. Levels NaN here are reported and left out of aggregates by the caller.
    """
    returns, a2c_return, random_return = (np.asarray(x, np.float64) for x in (returns, a2c_return, random_return))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (returns - random_return) / (a2c_return - random_return)
    return np.where(a2c_normalisable(a2c_return, random_return, optimal_return), out, np.nan)


def optimal_normalized(returns, optimal_return, random_return, min_gap: float = MIN_GAP):
    """(R − R_random) / (V* − R_random), V* the level's DP optimum: 1 is optimal, 0 is
    random. Needs no antagonist, so a level where A2C barely beats random does not blow up;
    NaN only where the optimum itself does not beat random (nothing to learn)."""
    returns, optimal_return, random_return = (np.asarray(x, np.float64) for x in (returns, optimal_return,
                                                                                  random_return))
    gap = optimal_return - random_return
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (returns - random_return) / gap
    return np.where(gap > min_gap, out, np.nan)


def aggregate(scores: np.ndarray, reps: int = 2000, seed: int = 0, ci: float = 0.95) -> dict:
    """IQM, mean, median and optimality gap of ``scores [runs, tasks]`` with 95 % CIs.

    Tasks with any NaN (not normalisable) are dropped first; their count is reported.
    Returns ``{"iqm", "iqm_ci", "mean", "mean_ci", "median", "median_ci",
    "optimality_gap", "optimality_gap_ci", "num_tasks", "num_runs", "dropped_tasks"}``.
    """
    scores = np.asarray(scores, np.float64)
    if scores.ndim != 2:
        raise ValueError("scores must be a [runs, tasks] matrix")
    keep = ~np.any(np.isnan(scores), axis=0)
    kept = scores[:, keep]
    out = {"num_runs": int(scores.shape[0]), "num_tasks": int(keep.sum()), "dropped_tasks": int((~keep).sum())}
    if kept.size == 0:
        for name in AGGREGATES:
            out[name], out[name + "_ci"] = float("nan"), [float("nan"), float("nan")]
        return out
    from rliable import library as rly

    names, fns = list(AGGREGATES), _aggregate_fns()

    def _all(x):
        return np.array([fns[n](x) for n in names])

    with _seeded_global_rng(seed), warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch's RandomState deprecation
        point, interval = rly.get_interval_estimates({"m": kept}, _all, reps=reps, confidence_interval_size=ci)
    for i, name in enumerate(names):
        out[name] = float(point["m"][i])
        out[name + "_ci"] = [float(interval["m"][0, i]), float(interval["m"][1, i])]
    return out


def performance_profile(scores: np.ndarray, taus: np.ndarray, reps: int = 2000, seed: int = 0):
    """Fraction of (run, task) scores above each τ, with stratified-bootstrap CIs:
    ``(profile [len(taus)], ci [2, len(taus)])``."""
    from rliable import library as rly

    scores = np.asarray(scores, np.float64)
    kept = scores[:, ~np.any(np.isnan(scores), axis=0)]
    with _seeded_global_rng(seed):
        profiles, cis = rly.create_performance_profile(
            {"m": kept}, np.asarray(taus), reps=reps, confidence_interval_size=0.95
        )
    return profiles["m"], cis["m"]
