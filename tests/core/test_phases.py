"""The phases' shared mechanics: gradient sums, the Ended record's merge."""

from __future__ import annotations

import jax
import numpy as np

from groove_core.phases import merge_ended, sum_gradients
from groove_core.records import Ended


def test_sum_gradients_adds_learners_whatever_their_sizes():
    rng = np.random.default_rng(0)
    per_lifetime = rng.normal(size=(4, 3)).astype(np.float32)  # 4 lifetimes' gradients
    parts = [per_lifetime[:1].sum(0), per_lifetime[1:].sum(0)]  # learners of 1 and 3
    got = sum_gradients([{"w": p} for p in parts])["w"]
    np.testing.assert_allclose(got / 4, per_lifetime.mean(0), rtol=1e-6)
    assert got.dtype == np.float32
    # Averaging the learners' means would weight the one-lifetime learner 3x too much.
    assert not np.allclose((parts[0] / 1 + parts[1] / 3) / 2, per_lifetime.mean(0))


def _ended(rows, valid):
    rows, valid = np.asarray(rows, np.int32), np.asarray(valid)
    f = rows.astype(np.float32)
    return Ended(rows=rows, valid=valid, evaluated=valid, report=valid, level_ids=rows + 100,
                 levels={"x": f[:, None] * np.ones((1, 2), np.float32)}, final_return=f, random_return=f,
                 optimal_return=f, pvl=f, l1_value_loss=f)


def test_merge_orders_rows_drops_padding_and_appends_lost_rows():
    a = _ended([5, 4, 4, 4], [True, True, False, False])
    b = _ended([1, 1], [True, False])
    out = merge_ended([a, None, b], lost_rows=[7, 6], template_level={"x": np.zeros(2, np.float32)})
    v = np.asarray(out.valid)
    assert out.rows[v].tolist() == [1, 4, 5, 6, 7] and v.sum() == 5 and v.size == 8
    assert out.level_ids[v][:3].tolist() == [101, 104, 105]
    assert out.evaluated[v].tolist() == [True, True, True, False, False]
    assert out.report[v].tolist() == out.evaluated[v].tolist()
    np.testing.assert_array_equal(out.levels["x"][v][:3], [[1, 1], [4, 4], [5, 5]])
    assert merge_ended([None, None]) is None
    assert jax.tree.structure(out) == jax.tree.structure(a)
