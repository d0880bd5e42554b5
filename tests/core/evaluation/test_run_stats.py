"""Run-level statistics: intervals over meta-training runs, the union drop, the tests."""

import math

import numpy as np
import pytest

from groove_core.evaluation import run_stats, stats


def _correlated_arm(rng, runs=5, tasks=40, run_sd=0.3, task_sd=0.02):
    """Scores whose runs differ by a shared offset on every task (one η scored on all
    tasks), around a population mean of 0.5: the spread that matters is between runs."""
    offsets = rng.normal(0.0, run_sd, size=(runs, 1))
    level = rng.uniform(0.4, 0.6, size=(1, tasks))
    return level - level.mean() + 0.5 + offsets + rng.normal(0.0, task_sd, size=(runs, tasks))


def test_run_level_interval_covers_the_spread_between_runs_and_the_per_task_one_does_not():
    # Over repeated experiments, a 95 % interval of the arm's mean should contain the
    # population mean (0.5) most of the time. Resampling whole runs does (the percentile
    # bootstrap with 5 runs runs a little under nominal); rliable's stratified bootstrap,
    # which resamples runs within each task independently, averages the run offsets away
    # and is far too narrow.
    rng = np.random.default_rng(0)
    covered_runs = covered_tasks = 0
    trials = 40
    for i in range(trials):
        m = _correlated_arm(rng)
        lo, hi = run_stats.run_bootstrap(m, reps=1000, seed=i)["mean_ci"]
        covered_runs += lo <= 0.5 <= hi
        slo, shi = stats.aggregate(m, reps=300, seed=i)["mean_ci"]
        covered_tasks += slo <= 0.5 <= shi
    assert covered_runs / trials >= 0.7
    assert covered_tasks / trials <= 0.35
    # And on one draw: the run-level interval is as wide as the runs' means are apart.
    m = _correlated_arm(np.random.default_rng(1))
    run_ci = run_stats.run_bootstrap(m, reps=2000)["mean_ci"]
    task_ci = stats.aggregate(m, reps=500)["mean_ci"]
    run_means = m.mean(axis=1)
    assert run_ci[1] - run_ci[0] > 0.5 * (run_means.max() - run_means.min())
    assert task_ci[1] - task_ci[0] < 0.5 * (run_ci[1] - run_ci[0])


def test_a_task_undefined_in_one_arm_is_dropped_for_every_arm_and_listed():
    a = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    b = np.array([[0.1, np.nan, 0.3], [0.4, 0.5, 0.6]])
    kept, tasks, dropped = run_stats.common_tasks({"groove": a, "lpg": b}, ["t0", "t1", "t2"])
    assert tasks == ["t0", "t2"] and dropped == ["t1"]
    np.testing.assert_array_equal(kept["groove"], a[:, [0, 2]])
    np.testing.assert_array_equal(kept["lpg"], b[:, [0, 2]])
    with pytest.raises(ValueError, match="matrix"):
        run_stats.common_tasks({"a": a[:, :2]}, ["t0", "t1", "t2"])


def test_exact_permutation_p_matches_the_hand_count():
    # 2 against 2: the 6 splits of {1, 2, 3, 4} give mean differences 2, 1, 0, 0, −1, −2;
    # the observed split ({3, 4} against {1, 2}) is the one largest of them: p = 1/6.
    r = run_stats.permutation_p(np.array([3.0, 4.0]), np.array([1.0, 2.0]))
    assert r["exact"] and r["permutations"] == 6
    assert r["p"] == pytest.approx(1 / 6)
    # {2, 4} against {1, 3}: difference 1, reached or passed by 2 of 6 splits.
    assert run_stats.permutation_p(np.array([2.0, 4.0]), np.array([1.0, 3.0]))["p"] == pytest.approx(2 / 6)
    # 3 against 3 fully apart: the smallest p that design can give, 1 / C(6, 3).
    r = run_stats.permutation_p(np.array([0.44, 0.76, 0.57]), np.array([0.23, 0.42, 0.39]))
    assert r["p"] == pytest.approx(1 / 20) and r["smallest_possible_p"] == pytest.approx(0.05)
    # The other direction is not significant.
    assert run_stats.permutation_p(np.array([0.44, 0.76, 0.57]), np.array([0.23, 0.42, 0.39]), "less")["p"] == 1.0
    # Two-sided, the extreme split counts in both tails: 2 / 20.
    r = run_stats.permutation_p(np.array([0.44, 0.76, 0.57]), np.array([0.23, 0.42, 0.39]), "two-sided")
    assert r["p"] == pytest.approx(0.1) and r["smallest_possible_p"] == pytest.approx(0.1)


def test_paired_sign_flip_p_matches_the_hand_count():
    # Differences 1, −2, 3 (mean 2/3): the 8 sign patterns sum to ±6, ±4, ±2, ±0; the 6 whose
    # |sum| reaches 2 give two-sided p = 6/8; one-sided ("greater"), sums 6, 4, 2: 3/8.
    assert run_stats.paired_permutation_p(np.array([1.0, -2.0, 3.0]))["p"] == pytest.approx(0.75)
    assert run_stats.paired_permutation_p(np.array([1.0, -2.0, 3.0]), "greater")["p"] == pytest.approx(3 / 8)
    # Every pair the same way: the least 3 pairs allow, 2/8 two-sided.
    r = run_stats.paired_permutation_p(np.array([-0.008, -0.014, -0.021]))
    assert r["p"] == pytest.approx(0.25) and r["smallest_possible_p"] == pytest.approx(0.25) and r["permutations"] == 8


def test_compare_reports_every_aggregate_over_runs():
    rng = np.random.default_rng(3)
    a = _correlated_arm(rng) + 0.3
    b = _correlated_arm(rng)
    out = run_stats.compare(a, b, reps=500)
    for name in run_stats.AGGREGATES:
        assert len(out["a"][name + "_per_run"]) == 5
        d = out["difference"][name]
        assert d["ci"][0] <= d["value"] <= d["ci"][1]
        assert 0 < d["permutation"]["p"] <= 1 and d["permutation"]["permutations"] == math.comb(10, 5)
    iqm = out["difference"]["iqm"]
    assert iqm["value"] == pytest.approx(run_stats.iqm(a) - run_stats.iqm(b))
    # Welch over the per-run IQMs, as scipy computes it.
    from scipy import stats as sps

    t = sps.ttest_ind(run_stats.per_run(a, "iqm"), run_stats.per_run(b, "iqm"), equal_var=False,
                      alternative="greater")
    assert iqm["welch"]["p"] == pytest.approx(t.pvalue)
    # The gap and the failure share are lower-is-better: their tests look the other way.
    assert out["difference"]["optimality_gap"]["permutation"]["alternative"] == "less"


def test_one_run_gives_no_interval_not_a_zero_width_one():
    out = run_stats.run_bootstrap(np.array([[0.2, 0.4, 0.9]]))
    assert out["iqm_ci"] is None and out["mean"] == pytest.approx(0.5)


def test_fails_more_is_the_papers_ratio():
    assert run_stats.fails_more(0.5, 0.25) == pytest.approx(100.0)
    assert math.isnan(run_stats.fails_more(0.5, 0.0))
    a = np.array([[0.9, 0.9, 0.5, 0.9], [0.9, 0.9, 0.9, 0.5]])  # 2 of 8 under 0.75
    b = np.array([[0.5, 0.5, 0.9, 0.9], [0.5, 0.9, 0.5, 0.9]])  # 4 of 8
    assert run_stats.compare(a, b, reps=200)["fails_more"]["value"] == pytest.approx(100.0)


def test_optimal_normalisation_needs_no_antagonist():
    # maze_004's case: A2C barely beats random, so the A2C score explodes; V* does not.
    assert stats.a2c_normalized(0.272, 0.192, 0.160) == pytest.approx(3.5)
    assert stats.optimal_normalized(0.272, 0.9, 0.160) == pytest.approx(0.112 / 0.74)
    assert stats.optimal_normalized(0.9, 0.9, 0.160) == pytest.approx(1.0)
    assert np.isnan(stats.optimal_normalized(0.1, 0.1, 0.1))


def test_iqm_is_scipys_trim_mean_to_the_bit():
    # run_stats.iqm skips scipy's argument handling for speed; it must stay scipy's value exactly
    # (committed reports are reproduced byte for byte), ties and odd sizes included.
    from scipy import stats as sps

    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 4, 5, 7, 64, 65, 320, 321):
        for x in (rng.normal(size=n), rng.integers(0, 3, size=n).astype(float)):
            assert run_stats.iqm(x.reshape(1, -1)) == float(sps.trim_mean(x, 0.25))
    assert np.isnan(run_stats.iqm(np.array([[0.5, np.nan, 1.0]])))
