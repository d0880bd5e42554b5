"""The DP optimum against an independent expectimax, Monte Carlo and simple bounds."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.envs import gridworld as gw
from groove_core.envs.gridworld import MAX_CELLS, MAX_OBJECTS, MAX_SIZE, Level
from groove_core.envs.levels import HANDCRAFTED_SPECS, handcrafted_level, sample_level, stack_levels
from groove_core.envs.optimal import greedy_action, optimal_q_values, optimal_return, optimal_returns

# (d_row, d_col) for up, down, left, right, stay, written out again on purpose.
MOVES = [(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)]


def make_level(height, width, start, objects, max_steps, walls=()):
    """A Level from (row, col) coordinates; objects are (row, col, reward, p_term, p_respawn)."""
    cell = lambda rc: rc[0] * MAX_SIZE + rc[1]  # noqa: E731
    wall_mask = np.zeros(MAX_CELLS, bool)
    for rc in walls:
        wall_mask[cell(rc)] = True
    pad = MAX_OBJECTS - len(objects)
    col = lambda i: np.array([o[i] for o in objects] + [0.0] * pad, np.float32)  # noqa: E731
    return Level(
        height=jnp.int32(height),
        width=jnp.int32(width),
        walls=jnp.asarray(wall_mask),
        start=jnp.int32(cell(start)),
        obj_cell=jnp.asarray([cell(o[:2]) for o in objects] + [0] * pad, jnp.int32),
        obj_valid=jnp.arange(MAX_OBJECTS) < len(objects),
        obj_reward=jnp.asarray(col(2)),
        obj_p_terminate=jnp.asarray(col(3)),
        obj_p_respawn=jnp.asarray(col(4)),
        max_steps=jnp.int32(max_steps),
        lifetime=jnp.int32(1),
    )


def expectimax(height, width, start, objects, max_steps, walls=(), policy=None):
    """Exact expected return by recursion over every stochastic outcome, in plain Python.

    Written from the dynamics' description, sharing no code with the DP. With
    ``policy(t, pos, present) -> action`` it evaluates that policy instead of maximising.
    """
    walls = set(walls)

    def moved(pos, a):
        r, c = pos[0] + MOVES[a][0], pos[1] + MOVES[a][1]
        if not (0 <= r < height and 0 <= c < width) or (r, c) in walls:
            return pos
        return (r, c)

    @functools.lru_cache(maxsize=None)
    def value(t, pos, present):
        if t == max_steps:
            return 0.0
        outcomes = []
        actions = range(5) if policy is None else [policy(t, pos, present)]
        for a in actions:
            npos = moved(pos, a)
            hit = [k for k, o in enumerate(objects) if present[k] and (o[0], o[1]) == npos]
            reward = sum(objects[k][2] for k in hit)
            p_term = min(1.0, sum(objects[k][3] for k in hit))
            left = tuple(p and k not in hit for k, p in enumerate(present))
            absent = [k for k, p in enumerate(left) if not p]
            future = 0.0
            for comes_back in itertools.product([False, True], repeat=len(absent)):
                prob, now = 1.0, list(left)
                for k, back in zip(absent, comes_back):
                    q = objects[k][4]
                    prob *= q if back else 1.0 - q
                    now[k] = back
                if prob > 0.0:
                    future += prob * value(t + 1, npos, tuple(now))
            outcomes.append(reward + (1.0 - p_term) * future)
        return max(outcomes)

    return value(0, tuple(start), tuple(True for _ in objects))


def tiny_specs(n, seed):
    """Random tiny levels with corner cases: p in {0, 1} as well as fractional."""
    rng = np.random.default_rng(seed)
    specs = []
    for _ in range(n):
        h, w = int(rng.integers(2, 4)), int(rng.integers(2, 4))
        cells = [(r, c) for r in range(h) for c in range(w)]
        order = rng.permutation(len(cells))
        n_walls = int(rng.integers(0, 2)) if h * w > 4 else 0
        n_obj = int(rng.integers(1, min(3, h * w - n_walls - 1) + 1))
        walls = [cells[i] for i in order[:n_walls]]
        start = cells[order[n_walls]]
        pick = lambda: float(rng.choice([0.0, 1.0, rng.uniform(0.05, 0.95)]))  # noqa: E731
        objects = [
            (*cells[i], float(rng.uniform(-1, 1)), pick(), pick())
            for i in order[n_walls + 1 : n_walls + 1 + n_obj]
        ]
        horizon = int(rng.integers(1, 6))
        specs.append(dict(height=h, width=w, start=start, objects=objects, max_steps=horizon, walls=walls))
    return specs


@pytest.fixture(scope="module")
def dp():
    return jax.jit(optimal_return)


@pytest.mark.parametrize("spec", tiny_specs(12, seed=0))
def test_dp_equals_expectimax_on_tiny_levels(dp, spec):
    want = expectimax(**spec)
    got = float(dp(make_level(**spec)))
    assert got == pytest.approx(want, rel=1e-5, abs=1e-5), spec


def test_dp_equals_expectimax_in_a_walled_corridor(dp):
    # A wall forces a detour; the good object respawns, the bad one is lava (p_respawn 1)
    # next to the start. Occupancy collection makes staying on the lava cell costly.
    spec = dict(
        height=2,
        width=3,
        start=(0, 0),
        walls=[(0, 1)],
        objects=[(0, 2, 1.0, 0.25, 0.5), (1, 0, -0.5, 0.0, 1.0)],
        max_steps=5,
    )
    want = expectimax(**spec)
    assert float(dp(make_level(**spec))) == pytest.approx(want, rel=1e-5)
    # Worth checking that this level is not trivial: the detour through the lava pays.
    assert want > 0.0


def test_reaching_an_object_on_the_last_step_counts(dp):
    # One terminating object at Manhattan distance 5: worth 1 with 5 steps, 0 with 4.
    obj = [(2, 3, 1.0, 1.0, 0.0)]
    assert float(dp(make_level(4, 4, (0, 0), obj, max_steps=5))) == pytest.approx(1.0)
    assert float(dp(make_level(4, 4, (0, 0), obj, max_steps=4))) == pytest.approx(0.0)


@pytest.mark.parametrize("spec", tiny_specs(4, seed=1))
def test_dp_beats_fixed_policies_exactly(dp, spec):
    got = float(dp(make_level(**spec)))
    stay = expectimax(**spec, policy=lambda t, pos, present: 4)
    right = expectimax(**spec, policy=lambda t, pos, present: 3)
    zigzag = expectimax(**spec, policy=lambda t, pos, present: t % 4)
    for v in (stay, right, zigzag):
        assert got >= v - 1e-5


def _rollout_returns(level, policy, key, episodes):
    """Returns of the first episode of each of ``episodes`` envs under the real `step`.

    policy(key, state) -> action. The scan runs max_steps steps, the longest episode.
    """

    def one(key):
        state = gw.reset(key, level)

        def body(carry, key):
            state, total, alive = carry
            k_act, k_step = jax.random.split(key)
            state, reward, done, _ = gw.step(k_step, state, policy(k_act, state), level)
            return (state, total + jnp.where(alive, reward, 0.0), alive & ~done), None

        keys = jax.random.split(key, int(level.max_steps))
        (_, total, alive), _ = jax.lax.scan(body, (state, jnp.float32(0.0), jnp.bool_(True)), keys)
        return total, alive

    totals, alive = jax.jit(jax.vmap(one))(jax.random.split(key, episodes))
    assert not np.any(np.asarray(alive)), "every episode must end within max_steps"
    return np.asarray(totals, np.float64)


def test_greedy_policy_monte_carlo_matches_dp(dp):
    # Stochastic termination and respawn on both objects; horizon short enough to store Q.
    level = make_level(
        3,
        4,
        (0, 0),
        [(1, 2, 1.0, 0.3, 0.25), (0, 1, -0.5, 0.2, 0.6), (2, 3, 0.4, 0.0, 0.1)],
        max_steps=12,
        walls=[(1, 1)],
    )
    q = optimal_q_values(level, 12)
    returns = _rollout_returns(
        level, lambda key, state: greedy_action(q, state, level), jax.random.PRNGKey(0), 40_000
    )
    mean, se = returns.mean(), returns.std(ddof=1) / np.sqrt(len(returns))
    want = float(dp(level))
    # The Q table's own start value must be the DP optimum too.
    assert float(jnp.max(q[11, level.start, gw.mask_index(level.obj_valid)])) == pytest.approx(want, rel=1e-5)
    assert se > 0.0
    assert abs(mean - want) < 5 * se, (mean, se, want)


@pytest.mark.parametrize("name", ["uniform", "stay", "right"])
def test_dp_beats_fixed_policies_on_random_levels(dp, name):
    policies = {
        "uniform": lambda key, state: jax.random.randint(key, (), 0, gw.NUM_ACTIONS),
        "stay": lambda key, state: jnp.int32(4),
        "right": lambda key, state: jnp.int32(3),
    }
    for seed in range(3):
        level = sample_level(jax.random.PRNGKey(seed))
        level = level.replace(max_steps=jnp.minimum(level.max_steps, 100))
        returns = _rollout_returns(level, policies[name], jax.random.PRNGKey(100 + seed), 2000)
        se = returns.std(ddof=1) / np.sqrt(len(returns))
        assert float(dp(level)) >= returns.mean() - 4 * se - 1e-6


def test_vmapped_batch_equals_single_levels(dp):
    levels = [sample_level(jax.random.PRNGKey(s)) for s in range(5)] + [handcrafted_level("sparse", 3)]
    batch = jax.jit(jax.vmap(optimal_return))(stack_levels(levels))
    single = np.array([float(dp(lv)) for lv in levels])
    assert len({int(lv.max_steps) for lv in levels}) > 1  # the dynamic horizons differ
    np.testing.assert_allclose(np.asarray(batch), single, rtol=1e-5, atol=1e-6)
    mapped = jax.jit(optimal_returns)(stack_levels(levels))
    np.testing.assert_allclose(np.asarray(mapped), single, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def handcrafted_values(dp):
    return {name: float(dp(handcrafted_level(name, 0))) for name in HANDCRAFTED_SPECS}


def test_handcrafted_values_are_sensible(handcrafted_values):
    v = handcrafted_values
    print({k: round(x, 4) for k, x in v.items()})
    # Sparse: the terminating +1 object is reachable within 50 steps around the -1 one.
    assert v["sparse"] == pytest.approx(1.0)
    # Upper bounds: each positive object pays once plus at most max_steps * p_respawn
    # expected respawns; with p_terminate 0.1 at most 10 collections are expected.
    for name in ("dense", "long", "long_dense"):
        _, objects, max_steps = HANDCRAFTED_SPECS[name]
        bound = sum(1.0 + max_steps * pr for r, pt, pr in objects if r > 0)
        n_pos = sum(1 for r, _, _ in objects if r > 0)
        assert n_pos <= v[name] <= bound, name
        # A good policy gets most of the way to that bound on these open grids.
        assert v[name] >= 0.75 * bound, name
    assert 1.0 <= v["longer"] <= 10.0
