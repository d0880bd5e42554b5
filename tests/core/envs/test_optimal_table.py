"""The DP over a level space's own table (its grids' rows, its objects' masks) gives the
padded DP's values to the last bit."""

import jax
import numpy as np
import pytest

from groove_core.envs.gridworld import MAX_SIZE
from groove_core.envs.levels import LevelDistribution, sample_level
from groove_core.envs import gridworld as gw
from groove_core.envs.optimal import greedy_action, optimal_q_values, optimal_return, optimal_value_table

SPACES = {
    "small": LevelDistribution(min_size=3, max_size=4, wall_cells=2, max_objects=2, max_steps_range=(5, 30)),
    "public": LevelDistribution(max_steps_range=(5, 40)),  # 4–10 grids, up to 5 objects
}


@pytest.mark.parametrize("name", sorted(SPACES))
def test_table_sized_dp_equals_the_padded_dp(name):
    dist = SPACES[name]
    size, objects = dist.max_size, dist.max_objects
    levels = [sample_level(jax.random.PRNGKey(i), dist) for i in range(4)]
    padded = jax.jit(optimal_value_table)
    table = jax.jit(lambda lv: optimal_value_table(lv, size, objects))
    for level in levels:
        full, small = np.asarray(padded(level)), np.asarray(table(level))
        assert small.shape == (size * MAX_SIZE, 1 << objects)
        np.testing.assert_array_equal(small, full[: size * MAX_SIZE, : 1 << objects])
        assert float(optimal_return(level, size, objects)) == float(optimal_return(level))
    assert max(float(optimal_return(lv)) for lv in levels) > 0.0


def test_table_sized_q_values_equal_the_padded_ones():
    dist = SPACES["small"]
    size, objects, horizon = dist.max_size, dist.max_objects, 30
    level = sample_level(jax.random.PRNGKey(1), dist)
    full = np.asarray(jax.jit(optimal_q_values, static_argnums=1)(level, horizon))
    small = jax.jit(optimal_q_values, static_argnums=(1, 2, 3))(level, horizon, size, objects)
    assert small.shape == (horizon, size * MAX_SIZE, 1 << objects, gw.NUM_ACTIONS)
    np.testing.assert_array_equal(np.asarray(small), full[:, : size * MAX_SIZE, : 1 << objects])
    # The greedy policy indexes the small table as it does the padded one.
    state = gw.reset(jax.random.PRNGKey(0), level)
    assert int(greedy_action(small, state, level)) == int(greedy_action(full, state, level))
