"""Evaluation episodes and the training loop: exact returns of known policies, the random
policy against an independent policy evaluation, and the batched/chunked/lifetime-masked
training loops against the plain one."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import MAX_OBJECTS, MAX_SIZE, GridWorld
from groove_core.envs.levels import LevelDistribution, handcrafted_level, sample_level, stack_levels
from groove_core.evaluation.returns import evaluate_returns, random_policy_return
from groove_core.evaluation.train import Trainer, make_train, make_train_batch, train_batch_chunked
from groove_core.rules.a2c import A2C

ENV = GridWorld("tabular")
AGENT = make_agent("tabular", ENV)
UP, DOWN, LEFT, RIGHT, STAY = range(5)


def cell(r, c):
    return r * MAX_SIZE + c


def small_level(size, start, objects, max_steps, lifetime=100):
    """A wall-free level; objects are ((row, col), reward, p_terminate, p_respawn)."""
    pad = MAX_OBJECTS - len(objects)
    col = lambda i: jnp.asarray([o[i] for o in objects] + [0.0] * pad, jnp.float32)  # noqa: E731
    return handcrafted_level("sparse").replace(
        height=jnp.int32(size),
        width=jnp.int32(size),
        start=jnp.int32(cell(*start)),
        obj_cell=jnp.asarray([cell(*o[0]) for o in objects] + [0] * pad, jnp.int32),
        obj_valid=jnp.arange(MAX_OBJECTS) < len(objects),
        obj_reward=col(1),
        obj_p_terminate=col(2),
        obj_p_respawn=col(3),
        max_steps=jnp.int32(max_steps),
        lifetime=jnp.int32(lifetime),
    )


# A +1 goal in the far corner and a −1 trap, both ending the episode.
CORNER = small_level(4, (0, 0), [((3, 3), 1.0, 1.0, 0.0), ((3, 0), -1.0, 1.0, 0.0)], max_steps=12)


def _cells(obs):
    return obs // (1 << MAX_OBJECTS)


def test_deterministic_path_collects_the_goal():
    def policy(obs):  # right along the top row, then down the last column
        on_last_col = _cells(obs) % MAX_SIZE == 3
        action = jnp.where(on_last_col, DOWN, RIGHT)
        return jnp.where(jax.nn.one_hot(action, 5) > 0, 0.0, -1e9)

    ret = evaluate_returns(jax.random.PRNGKey(0), ENV, policy, CORNER, num_episodes=8)
    assert float(ret) == 1.0


def test_episode_runs_to_its_time_limit_and_counts_once():
    # An object that respawns every step pays +1 on every step spent on it (it never
    # terminates), so the only complete episode's return is its length.
    level = small_level(3, (0, 0), [((0, 1), 1.0, 0.0, 1.0)], max_steps=7)

    def policy(obs):
        action = jnp.where(_cells(obs) == cell(0, 0), RIGHT, STAY)
        return jnp.where(jax.nn.one_hot(action, 5) > 0, 0.0, -1e9)

    ret = jax.jit(lambda k: evaluate_returns(k, ENV, policy, level, num_episodes=4))(jax.random.PRNGKey(0))
    assert float(ret) == 7.0


def _uniform_policy_value(size, start, objects, max_steps):
    """Exact expected return of the uniform policy by backward induction, in numpy.

    Objects here all terminate on collection (p_terminate = 1), so the state is the
    cell alone. Written from the dynamics' description, sharing no code with the env.
    """
    moves = [(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)]
    rewards = {pos: r for pos, r, _, _ in objects}
    value = np.zeros((size, size))  # value with no steps left
    for _ in range(max_steps):
        new = np.zeros_like(value)
        for r in range(size):
            for c in range(size):
                total = 0.0
                for dr, dc in moves:
                    nr, nc = r + dr, c + dc
                    if not (0 <= nr < size and 0 <= nc < size):
                        nr, nc = r, c
                    total += rewards[(nr, nc)] if (nr, nc) in rewards else value[nr, nc]
                new[r, c] = total / len(moves)
        value = new
    return value[start]


def test_random_policy_return_matches_exact_policy_evaluation():
    spec = (4, (0, 0), [((3, 3), 1.0, 1.0, 0.0), ((3, 0), -1.0, 1.0, 0.0)], 12)
    exact = _uniform_policy_value(*spec)
    est = random_policy_return(jax.random.PRNGKey(3), ENV, CORNER, num_episodes=4096)
    # Returns lie in [-1, 1]: the standard error is below 1/64; this is over 4 of them.
    assert abs(float(est) - exact) < 0.07, (float(est), exact)


TINY = dict(num_envs=8, rollout_len=20, num_eval_episodes=16, num_curve_points=5)


@pytest.fixture(scope="module")
def two_levels():
    rand = sample_level(jax.random.PRNGKey(7), LevelDistribution(max_size=5, max_steps_range=(20, 40)))
    return stack_levels([CORNER, rand.replace(lifetime=jnp.int32(100))])


@pytest.fixture(scope="module")
def trainer():
    return Trainer(ENV, AGENT, A2C(), num_updates=10, **TINY)


@pytest.fixture(scope="module")
def single():
    return make_train(ENV, AGENT, A2C(), 10, **TINY)


def _assert_same(a, b):
    np.testing.assert_allclose(np.asarray(a.final_return), np.asarray(b.final_return), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(a.random_return), np.asarray(b.random_return), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(a.curve), np.asarray(b.curve), rtol=1e-5)


def test_batched_training_equals_per_level_training(two_levels, single):
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    batch = make_train_batch(ENV, AGENT, A2C(), 10, **TINY)(keys, two_levels)
    assert batch.final_return.shape == (2,) and batch.curve.shape == (2, 5)
    for i in range(2):
        one = single(keys[i], jax.tree.map(lambda x: x[i], two_levels))
        _assert_same(jax.tree.map(lambda x: x[i], batch), one)
    # The two levels are different problems: their curves cannot agree.
    assert not np.allclose(batch.curve[0], batch.curve[1])


def test_chunked_training_equals_one_jit(two_levels, trainer):
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    whole = make_train_batch(ENV, AGENT, A2C(), 10, **TINY)(keys, two_levels)
    chunks = []
    pieces = train_batch_chunked(trainer, keys, two_levels, chunk=4, on_chunk=chunks.append)
    assert chunks == [4, 4, 2]
    _assert_same(whole, pieces)


def test_training_is_reproducible_and_key_dependent(single):
    a, b = single(jax.random.PRNGKey(1), CORNER), single(jax.random.PRNGKey(1), CORNER)
    c = single(jax.random.PRNGKey(2), CORNER)
    _assert_same(a, b)
    assert not np.allclose(np.asarray(a.curve), np.asarray(c.curve), equal_nan=True)


def test_respect_lifetime_stops_learning_at_the_levels_lifetime():
    level = CORNER.replace(lifetime=jnp.int32(3))
    key = jax.random.PRNGKey(0)
    masked = Trainer(ENV, AGENT, A2C(), num_updates=10, respect_lifetime=True, **TINY)
    short = Trainer(ENV, AGENT, A2C(), num_updates=3, **TINY)
    full = Trainer(ENV, AGENT, A2C(), num_updates=10, **TINY)
    run = lambda t: jax.jit(lambda k: t.advance(t.init(k, level), level))(key)  # noqa: E731
    p_masked, p_short, p_full = (run(t).agent_params for t in (masked, short, full))
    for x, y in zip(jax.tree.leaves(p_masked), jax.tree.leaves(p_short)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    assert not np.allclose(p_masked["params"]["policy"], p_full["params"]["policy"])


def test_curve_rises_as_a2c_learns_the_corner_level():
    train = make_train(ENV, AGENT, A2C(), 40, num_envs=16, num_eval_episodes=64, num_curve_points=8)
    res = train(jax.random.PRNGKey(0), CORNER)
    curve = np.asarray(res.curve)
    assert curve.shape == (8,) and np.all(np.isfinite(curve))
    assert curve[-1] > curve[0] + 0.5, curve
    assert float(res.final_return) > float(res.random_return) + 0.5
