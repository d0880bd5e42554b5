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
