"""The power of a campaign's test: the chance that the exact permutation test over runs rejects
at ``alpha`` when the arms truly differ by ``effect``, with per-run scores spread by ``sd``.

The test is the one the report runs (`groove_core.evaluation.run_stats.permutation_p`, scipy's
exact permutation test of the difference in means, the observed split counted among the
splits; two-sided doubles the smaller tail), applied to simulated campaigns whose per-run
scores are normal. With few runs the test is discrete: 3 against 3 can never reject at 0.05
two-sided, whatever the effect, and the power says so (0).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

EXACT_SPLITS = 20_000  # enumerate every split up to this many; beyond, a fixed random sample of them
SAMPLED_SPLITS = 4_000
SIMULATIONS = 4_000


def _splits(n_a: int, n_b: int, rng) -> np.ndarray:
    """``[splits, n_a + n_b]`` 0/1 rows, each a choice of the runs called arm a; row 0 is the
    observed split (the first ``n_a`` runs)."""
    n = n_a + n_b
    if math.comb(n, n_a) <= EXACT_SPLITS:
        rows = [np.isin(np.arange(n), c) for c in itertools.combinations(range(n), n_a)]
        return np.array(rows, np.float64)
    rows = [np.arange(n) < n_a]
    for _ in range(SAMPLED_SPLITS - 1):
        rows.append(np.isin(np.arange(n), rng.choice(n, n_a, replace=False)))
    return np.array(rows, np.float64)


def permutation_power(n_a: int, n_b: int, effect: float, sd: float, alpha: float = 0.05,
                      alternative: str = "greater", sims: int = SIMULATIONS, seed: int = 0) -> float:
    """The rejection rate over ``sims`` simulated campaigns (a's runs ~ N(effect, sd), b's ~ N(0, sd))."""
    if n_a < 1 or n_b < 1:
        return 0.0
    rng = np.random.default_rng(seed)
    splits = _splits(n_a, n_b, rng)
    z = rng.normal(0.0, sd, size=(sims, n_a + n_b))
    z[:, :n_a] += effect
    total = z.sum(axis=1, keepdims=True)
    sum_a = z @ splits.T  # [sims, splits]
    stat = sum_a / n_a - (total - sum_a) / n_b
    observed = stat[:, :1]
    tol = 1e-12 * np.maximum(1.0, np.abs(observed))  # scipy's own tolerance for ties
    p_greater = np.mean(stat >= observed - tol, axis=1)
    p_less = np.mean(stat <= observed + tol, axis=1)
    if alternative == "greater":
        p = p_greater
    elif alternative == "less":
        p = p_less
    else:
        p = np.minimum(1.0, 2.0 * np.minimum(p_greater, p_less))
    return float(np.mean(p <= alpha))


def runs_for_power(effect: float, sd: float, alpha: float = 0.05, alternative: str = "greater",
                   target: float = 0.8, most: int = 100) -> int | None:
    """The fewest seeds per arm (equal arms) whose power reaches ``target``; None beyond ``most``."""
    lo = 2
    if permutation_power(most, most, effect, sd, alpha, alternative) < target:
        return None
    hi = most
    while lo < hi:  # power rises with runs: bisect
        mid = (lo + hi) // 2
        if permutation_power(mid, mid, effect, sd, alpha, alternative) >= target:
            hi = mid
        else:
            lo = mid + 1
    return lo


def pooled_sd(groups: list[list[float]]) -> float:
    """The within-arm SD of per-run scores, pooled over arms (each arm's own mean removed)."""
    dev = [x - np.mean(g) for g in groups if len(g) > 1 for x in g]
    dof = sum(len(g) - 1 for g in groups if len(g) > 1)
    if dof < 1:
        raise ValueError("a spread needs an arm with at least two runs")
    return float(math.sqrt(np.sum(np.square(dev)) / dof))


def statement(n_a: int, n_b: int, effect: float, sd: float, alpha: float, alternative: str) -> dict:
    """What registration prints and records: the planned power and the seeds 80 % would need."""
    return {"runs": [n_a, n_b], "effect": effect, "sd": sd, "alpha": alpha, "alternative": alternative,
            "power": permutation_power(n_a, n_b, effect, sd, alpha, alternative),
            "seeds_for_80": runs_for_power(effect, sd, alpha, alternative)}
