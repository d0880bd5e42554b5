"""Statistics between arms with the meta-training run as the unit.

One η is scored on every task, so a run's task scores are correlated: a good meta-training
seed is good on most tasks. rliable's stratified bootstrap (`stats.aggregate`) resamples
runs *within* each task, which breaks that correlation; it measures the spread within one
run's evaluation, not between meta-training seeds. Between arms, whole runs are resampled
(a run keeps its vector over tasks) and the tests are over runs:

    common_tasks(arms, tasks)      drop a task for every arm when any arm cannot score it
    run_bootstrap(m)               each aggregate of a runs × tasks matrix, CI over runs
    mean_ci(x), mean_difference_ci(x, y)   intervals of per-run means, runs resampled
    compare(a, b)                  arm intervals, the difference's interval, the exact
                                   permutation test and Welch's t over per-run aggregates
    paired_permutation_p(d)        the exact sign-flip test over per-seed differences

Matrices are ``[runs, tasks]`` of normalised scores. Host-side numpy, scipy and arch
(the bootstrap rliable itself is built on); no JAX.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from arch.bootstrap import IIDBootstrap, IndependentSamplesBootstrap
from scipy import stats as sps

THRESHOLD = 0.75  # "under 75 % of A2C", the paper's failure line
AGGREGATES = ("iqm", "mean", "optimality_gap", "share_below_75")
# Monte Carlo permutation count when the exact enumeration would exceed EXACT_LIMIT partitions.
EXACT_LIMIT = 200_000
MC_PERMUTATIONS = 100_000


def _flat(m: np.ndarray) -> np.ndarray:
    return np.asarray(m, np.float64).reshape(-1)


def iqm(m) -> float:
    """Mean of the middle 50 % of all (run, task) scores (rliable's IQM).

    `scipy.stats.trim_mean(x, 0.25)` computed as it computes it (the same cut and the same
    partition, so the same float), without its per-call argument handling, which took 95 % of
    a bootstrap's time: every resample of every interval calls this."""
    x = _flat(m)
    if x.size == 0 or np.isnan(x).any():
        return float("nan")
    lo = int(0.25 * x.size)
    hi = x.size - lo
    return float(np.mean(np.partition(x, (lo, hi - 1))[lo:hi]))


def mean(m) -> float:
    return float(np.mean(_flat(m)))


def optimality_gap(m) -> float:
    """Mean shortfall below 1 (A2C's level): max(1 − score, 0)."""
    return float(np.mean(np.maximum(1.0 - _flat(m), 0.0)))


def share_below_75(m) -> float:
    """Share of (run, task) scores under 75 % of the normaliser."""
    return float(np.mean(_flat(m) < THRESHOLD))


AGGREGATE_FNS = {"iqm": iqm, "mean": mean, "optimality_gap": optimality_gap, "share_below_75": share_below_75}


def common_tasks(arms: dict[str, np.ndarray], tasks: list[str]) -> tuple[dict[str, np.ndarray], list[str], list[str]]:
    """Keep the tasks every run of every arm scores (no NaN anywhere in its column).

    Returns ``(matrices with the kept columns, kept task names, dropped task names)``: a
    task undefined in one arm is dropped for all, so every arm is scored on the same set.
    """
    ok = np.ones(len(tasks), bool)
    for m in arms.values():
        m = np.asarray(m, np.float64)
        if m.ndim != 2 or m.shape[1] != len(tasks):
            raise ValueError(f"each arm must be a [runs, {len(tasks)}] matrix, got {m.shape}")
        ok &= np.isfinite(m).all(axis=0)
    kept = {a: np.asarray(m, np.float64)[:, ok] for a, m in arms.items()}
    return kept, [t for t, k in zip(tasks, ok) if k], [t for t, k in zip(tasks, ok) if not k]


def per_run(m: np.ndarray, name: str) -> np.ndarray:
    """The aggregate of each run's own task vector: ``[runs]``."""
    fn = AGGREGATE_FNS[name]
    return np.array([fn(row[None, :]) for row in np.asarray(m, np.float64)])


def _bootstrap(*data, fn, reps: int, seed: int, ci: float) -> list[float] | None:
    """Percentile interval of ``fn`` over resamples of the rows of each array in ``data``
    (one array: `IIDBootstrap`; two: `IndependentSamplesBootstrap`, each resampled on its
    own). Resamples where ``fn`` is undefined (NaN) are left out; None when all are."""
    cls = IIDBootstrap if len(data) == 1 else IndependentSamplesBootstrap
    bs = cls(*data, seed=np.random.default_rng(seed))
    draws = bs.apply(lambda *x: np.atleast_1d(fn(*x)), reps=reps)[:, 0]
    draws = draws[np.isfinite(draws)]
    if draws.size == 0:
        return None
    tail = 100.0 * (1.0 - ci) / 2.0
    lo, hi = np.percentile(draws, [tail, 100.0 - tail])
    return [float(lo), float(hi)]


def run_bootstrap(m: np.ndarray, reps: int = 5000, seed: int = 0, ci: float = 0.95) -> dict:
    """Each aggregate of ``m [runs, tasks]`` with a percentile interval from resampling whole
    runs (rows) with replacement. With one run there is no spread to resample: the
    interval is None, never a zero-width one that reads as certainty."""
    m = np.asarray(m, np.float64)
    out = {"runs": int(m.shape[0]), "tasks": int(m.shape[1])}
    for name, fn in AGGREGATE_FNS.items():
        out[name] = fn(m)
        out[name + "_ci"] = _bootstrap(m, fn=fn, reps=reps, seed=seed, ci=ci) if m.shape[0] > 1 else None
        out[name + "_per_run"] = per_run(m, name).tolist()
    return out


def mean_ci(x, reps: int = 5000, seed: int = 0, ci: float = 0.95) -> list[float] | None:
    """Percentile interval of the mean of per-run scores ``x``, resampling runs; None for one run."""
    x = np.asarray(x, np.float64)
    return _bootstrap(x, fn=np.mean, reps=reps, seed=seed, ci=ci) if x.size > 1 else None


def mean_difference_ci(x, y, reps: int = 5000, seed: int = 0, ci: float = 0.95) -> list[float] | None:
    """Percentile interval of mean(x) − mean(y) over per-run scores, each arm's runs resampled on
    their own; None when an arm has one run."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.size < 2 or y.size < 2:
        return None
    return _bootstrap(x, y, fn=lambda a, b: np.mean(a) - np.mean(b), reps=reps, seed=seed, ci=ci)


def permutation_p(x: np.ndarray, y: np.ndarray, alternative: str = "greater", seed: int = 0) -> dict:
    """Two-sample permutation test of mean(x) − mean(y) over runs; exact (every split of
    the pooled runs) when there are at most `EXACT_LIMIT` splits, else Monte Carlo with its
    count stated."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    splits = math.comb(x.size + y.size, x.size)
    exact = splits <= EXACT_LIMIT
    res = sps.permutation_test(
        (x, y), lambda a, b, axis: np.mean(a, axis=axis) - np.mean(b, axis=axis), vectorized=True,
        permutation_type="independent", alternative=alternative,
        n_resamples=np.inf if exact else MC_PERMUTATIONS, rng=np.random.default_rng(seed))
    return {"statistic": float(res.statistic), "p": float(res.pvalue), "alternative": alternative,
            "exact": exact, "permutations": splits if exact else MC_PERMUTATIONS,
            "smallest_possible_p": _smallest_p(splits, alternative) if exact else None}


def paired_permutation_p(d: np.ndarray, alternative: str = "two-sided") -> dict:
    """Exact sign-flip test of mean(d) over paired differences (one per seed both arms
    trained): every one of the 2^n sign patterns."""
    d = np.asarray(d, np.float64)
    res = sps.permutation_test((d,), lambda a, axis: np.mean(a, axis=axis), vectorized=True,
                               permutation_type="samples", alternative=alternative, n_resamples=np.inf)
    return {"statistic": float(res.statistic), "p": float(res.pvalue), "alternative": alternative,
            "exact": True, "permutations": 2 ** d.size, "smallest_possible_p": _smallest_p(2 ** d.size, alternative)}


def _smallest_p(patterns: int, alternative: str) -> float:
    # scipy's two-sided p doubles the smaller tail, so the extreme pattern alone gives 2/patterns.
    return min(1.0, (2.0 if alternative == "two-sided" else 1.0) / patterns)


def welch(x: np.ndarray, y: np.ndarray, alternative: str = "greater") -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # scipy's warning for (near-)constant samples
        res = sps.ttest_ind(np.asarray(x, np.float64), np.asarray(y, np.float64), equal_var=False,
                            alternative=alternative)
    return {"t": float(res.statistic), "df": float(res.df), "p": float(res.pvalue), "alternative": alternative}


def fails_more(share_b: float, share_a: float) -> float:
    """The paper's "B fails on X % more levels than A": 100 × (share_b / share_a − 1);
    NaN when A fails on none (the ratio is undefined, not infinite evidence)."""
    return 100.0 * (share_b / share_a - 1.0) if share_a > 0 else float("nan")


def compare(a: np.ndarray, b: np.ndarray, reps: int = 5000, seed: int = 0, ci: float = 0.95,
            alternative: str = "greater") -> dict:
    """Arm ``a`` against arm ``b`` over the same tasks (``[runs, tasks]`` each).

    Per aggregate: each arm's value and run-level interval, and the difference a − b with
    the interval from resampling each arm's runs independently. The tests take each run's
    own aggregate as one observation: the exact permutation test (one-sided by
    ``alternative``) and Welch's t; with one run in an arm there are no intervals or tests
    (None), only the values. ``fails_more``: how many more levels (%) ``b`` has under
    75 % than ``a``, with its run-level interval.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape[1] != b.shape[1]:
        raise ValueError("both arms must be scored on the same tasks")
    out = {"a": run_bootstrap(a, reps, seed, ci), "b": run_bootstrap(b, reps, seed, ci), "difference": {}}
    both = a.shape[0] > 1 and b.shape[0] > 1
    for name, fn in AGGREGATE_FNS.items():
        diff = lambda x, y, fn=fn: fn(x) - fn(y)  # noqa: E731
        # Lower is better for the gap and the failure share: the test's direction turns with it.
        alt = alternative if name in ("iqm", "mean") else {"greater": "less", "less": "greater"}.get(alternative,
                                                                                                    alternative)
        xa, xb = per_run(a, name), per_run(b, name)
        entry = {"value": diff(a, b), "ci": _bootstrap(a, b, fn=diff, reps=reps, seed=seed, ci=ci) if both else None,
                 "permutation": permutation_p(xa, xb, alt, seed) if both else None}
        entry["welch"] = welch(xa, xb, alt) if both else None
        out["difference"][name] = entry
    share_a, share_b = share_below_75(a), share_below_75(b)
    ratio = lambda x, y: fails_more(share_below_75(y), share_below_75(x))  # noqa: E731
    out["fails_more"] = {"value": fails_more(share_b, share_a),
                         "ci": _bootstrap(a, b, fn=ratio, reps=reps, seed=seed, ci=ci) if both else None,
                         "note": "100 × (share of b under 75 % / share of a − 1); NaN when a has none"}
    return out
