"""Normalisation arithmetic and aggregate statistics against hand-computed values."""

import numpy as np
import pytest

from groove_core.evaluation.stats import a2c_normalized, aggregate


def test_a2c_normalized_by_hand():
    out = a2c_normalized([0.5, 2.0, 1.0, 3.0], [1.0, 1.0, 1.0, 2.0], [0.0, 0.0, 1.0, 0.0])
    assert out[0] == pytest.approx(0.5) and out[1] == pytest.approx(2.0) and out[3] == pytest.approx(1.5)
    assert np.isnan(out[2]), "A2C not beating random must not be divided by"


def test_aggregates_of_known_data():
    scores = np.arange(1, 13, dtype=float).reshape(3, 4)  # 12 scores 1..12
    agg = aggregate(scores, reps=200)
    assert agg["mean"] == pytest.approx(6.5)
    assert agg["median"] == pytest.approx(6.5)
    assert agg["iqm"] == pytest.approx(np.mean(np.arange(4, 10)))  # middle 50 %: 4..9
    assert agg["optimality_gap"] == pytest.approx(0.0)  # every score is >= 1
    lo, hi = agg["mean_ci"]
    assert lo < agg["mean"] < hi


def test_optimality_gap_and_dropped_tasks():
    scores = np.array([[0.5, np.nan, 1.5], [0.0, 1.0, 0.5]])
    agg = aggregate(scores, reps=200)
    assert agg["dropped_tasks"] == 1 and agg["num_tasks"] == 2
    # gap = mean(max(1 − x, 0)) over kept scores 0.5, 1.5, 0.0, 0.5
    assert agg["optimality_gap"] == pytest.approx((0.5 + 0 + 1.0 + 0.5) / 4)


def test_ci_is_repeatable_and_shrinks_with_runs():
    rng = np.random.RandomState(0)
    small, large = rng.normal(size=(3, 5)), rng.normal(size=(60, 5))
    assert aggregate(small, reps=300)["mean_ci"] == aggregate(small, reps=300)["mean_ci"]
    width = lambda a: np.diff(aggregate(a, reps=300)["mean_ci"])[0]  # noqa: E731
    assert width(large) < width(small)


def test_a_level_where_a2c_barely_beats_random_is_not_normalised():
    """One rule: A2C must beat random by more than 5 % of the random-to-optimal gap where V*
    is known. `sparse@4` of a bare run (A2C 0.000, random −0.008, V* 1) and a maze where A2C
    barely moved (0.192 against 0.160, V* 0.9) are dropped, not scored −4 or 3.5; a level
    A2C learns is scored as before, and without V* only A2C at random's level is dropped."""
    from groove_core.evaluation.stats import MIN_A2C_SHARE, a2c_normalisable

    returns, a2c = [-0.04, 0.2, 0.5, 0.5], [0.0, 0.192, 0.5, 0.5]
    rand, v_star = [-0.008, 0.16, 0.0, 0.0], [1.0, 0.9, 1.0, 1.0]
    out = a2c_normalized(returns, a2c, rand, v_star)
    assert np.isnan(out[:2]).all()
    np.testing.assert_allclose(out[2:], [1.0, 1.0])
    without = a2c_normalized(returns, a2c, rand)  # no V*: the margin is MIN_GAP only
    np.testing.assert_allclose(without[0], (-0.04 + 0.008) / 0.008)
    # The boundary: just above the share is normalisable, just below is not.
    assert a2c_normalisable(MIN_A2C_SHARE * 1.01, 0.0, 1.0) and not a2c_normalisable(MIN_A2C_SHARE * 0.99, 0.0, 1.0)
