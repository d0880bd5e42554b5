"""MinAtar through gymnax, checked against the reference `minatar` package.

Parity: for the same policies, the episodic returns (and lengths) of gymnax's port (as
wrapped by `groove_core.envs.minatar.MinAtar`, with sticky actions 0.1 selected; the default
is none, the paper's protocol) and of the reference
`minatar.Environment` (its default sticky actions 0.1) must agree within 4 standard
errors of their difference (Welch). Seeds are fixed, so the outcome is deterministic;
4 SE would be exceeded by chance with probability < 1e-4 per comparison, while the
negative control below shows a real difference (no sticky actions) is caught.

Each compared episode is the first episode of a fresh environment on both sides, so
both start with no-op as the "previous" sticky action.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import minatar
import numpy as np
import pytest

from groove_core.envs.minatar import MINATAR_GAMES, REFERENCE_STICKY_ACTION_PROB, MinAtar
from groove_core.rollout import collect, reset_envs

STICKY = REFERENCE_STICKY_ACTION_PROB  # parity with the reference package needs its sticky actions

Z_MAX = 4.0
RANDOM, FIXED, TRACK = 0, 1, 2  # policy modes


def _breakout_track_jax(obs):
    """Move the paddle toward the ball's column: obs [E, 10, 10, 4] -> minimal action [E]."""
    cols = jnp.arange(10)
    paddle = jnp.sum(obs[:, 9, :, 0] * cols, axis=-1)
    ball = jnp.sum(jnp.max(obs[:, :, :, 1], axis=1) * cols, axis=-1)
    return jnp.where(ball < paddle, 1, jnp.where(ball > paddle, 2, 0))  # left, right, no-op


def _breakout_track_np(state):
    paddle = np.argmax(state[9, :, 0])
    ball = np.argmax(state[:, :, 1].any(axis=0))
    return 1 if ball < paddle else (2 if ball > paddle else 0)


def _gymnax_runner(env: MinAtar, num_episodes: int):
    """Jitted ``run(key, mode, fixed_action) -> (returns [N], lengths [N])`` of first episodes."""
    params = env.default_params
    observe = jax.vmap(env.observe, in_axes=(0, None))
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    max_steps = env.max_episode_steps(params)
    track = env.game == "breakout"

    @jax.jit
    def run(key, mode, fixed_action):
        k_reset, key = jax.random.split(key)
        state = reset_envs(k_reset, env, params, num_episodes)

        def _running(carry):
            return (carry[-1] < max_steps) & ~jnp.all(carry[2])

        def _step(carry):
            key, state, finished, returns, lengths, t = carry
            key, k_act, k_env = jax.random.split(key, 3)
            obs = observe(state, params)
            action = jax.random.randint(k_act, (num_episodes,), 0, env.num_actions)
            action = jnp.where(mode == FIXED, fixed_action, action)
            if track:
                action = jnp.where(mode == TRACK, _breakout_track_jax(obs), action)
            state, _, done, info = step(jax.random.split(k_env, num_episodes), state, action, params)
            returns = jnp.where(done & ~finished, info["episode_return"], returns)
            lengths = lengths + (~finished).astype(jnp.int32)
            return key, state, finished | done, returns, lengths, t + 1

        zeros = jnp.zeros(num_episodes)
        init = (key, state, zeros.astype(bool), zeros, zeros.astype(jnp.int32), jnp.int32(0))
        _, _, finished, returns, lengths, _ = jax.lax.while_loop(_running, _step, init)
        return returns, lengths, finished

    def call(seed, mode, fixed_action=0):
        returns, lengths, finished = run(jax.random.key(seed), mode, fixed_action)
        assert bool(jnp.all(finished))
        return np.asarray(returns), np.asarray(lengths)

    return call


def _reference_episodes(game, mode, num_episodes, seed, max_steps, fixed_action=0, sticky=0.1):
    """Returns and lengths of ``num_episodes`` reference episodes, each in a fresh env."""
    rng = np.random.default_rng(seed)
    returns, lengths = np.zeros(num_episodes), np.zeros(num_episodes)
    for i in range(num_episodes):
        ref = minatar.Environment(game, sticky_action_prob=sticky)
        ref.seed(seed + i)
        minimal = ref.minimal_action_set()
        ref.reset()
        done, t, ret = False, 0, 0.0
        while not done and t < max_steps:  # gymnax's episode cap
            if mode == RANDOM:
                a = int(rng.integers(len(minimal)))
            elif mode == FIXED:
                a = fixed_action
            else:
                a = _breakout_track_np(ref.state())
            reward, done = ref.act(minimal[a])
            ret += reward
            t += 1
        returns[i], lengths[i] = ret, t
    return returns, lengths


def _welch_z(a, b):
    se = np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    diff = abs(a.mean() - b.mean())
    if se == 0.0:
        return 0.0 if diff == 0.0 else np.inf
    return diff / se


def _assert_consistent(game, label, gx, ref):
    for what, a, b in (("return", gx[0], ref[0]), ("length", gx[1], ref[1])):
        z = _welch_z(a, b)
        assert z <= Z_MAX, (
            f"{game} {label}: gymnax mean {what} {a.mean():.3f} vs reference {b.mean():.3f} "
            f"(n={a.size}, {b.size}; z={z:.2f})"
        )


# (game, policies): each policy is (label, mode, fixed action, episodes).
PARITY = {
    "breakout": [("uniform", RANDOM, 0, 2000), ("always no-op", FIXED, 0, 1000), ("track ball", TRACK, 0, 1000)],
    "asterix": [("uniform", RANDOM, 0, 500), ("always right", FIXED, 3, 400)],
    "space_invaders": [("uniform", RANDOM, 0, 600), ("always fire", FIXED, 3, 600)],
    "freeway": [("uniform", RANDOM, 0, 150), ("always up", FIXED, 1, 150)],
}


@pytest.fixture(scope="module")
def runners():
    cache = {}

    def get(game, num_episodes):
        if (game, num_episodes) not in cache:
            cache[game, num_episodes] = _gymnax_runner(MinAtar(game, sticky_action_prob=STICKY), num_episodes)
        return cache[game, num_episodes]

    return get


def _parity(game, runners):
    env = MinAtar(game, sticky_action_prob=STICKY)
    max_steps = int(env.max_episode_steps(env.default_params))
    for seed, (label, mode, fixed, n) in enumerate(PARITY[game]):
        gx = runners(game, n)(seed, mode, fixed)
        ref = _reference_episodes(game, mode, n, 1000 * (seed + 1), max_steps, fixed)
        _assert_consistent(game, label, gx, ref)


@pytest.mark.parametrize("game", ["breakout", "asterix"])
def test_parity_with_reference(game, runners):
    _parity(game, runners)


@pytest.mark.slow
@pytest.mark.parametrize("game", ["freeway", "space_invaders"])
def test_parity_with_reference_slow(game, runners):
    _parity(game, runners)


def test_parity_check_catches_missing_sticky_actions(runners):
    """Negative control: the reference *without* sticky actions differs detectably from the
    sticky gymnax wrapper under the ball-tracking policy, so the check above has power."""
    env = MinAtar("breakout", sticky_action_prob=STICKY)
    gx = runners("breakout", 1000)(2, TRACK)
    ref = _reference_episodes("breakout", TRACK, 30, 7, int(env.max_episode_steps(env.default_params)), sticky=0.0)
    assert _welch_z(gx[0], ref[0]) > Z_MAX


def test_without_sticky_actions_tracking_matches_reference_exactly():
    """Without sticky actions the tracking policy never misses in either implementation,
    so both clear the same bricks over the full 1000-step episode."""
    env = MinAtar("breakout", sticky_action_prob=0.0)
    max_steps = int(env.max_episode_steps(env.default_params))
    gx_returns, gx_lengths = _gymnax_runner(env, 8)(0, TRACK)
    ref_returns, _ = _reference_episodes("breakout", TRACK, 3, 11, max_steps, sticky=0.0)
    np.testing.assert_array_equal(gx_lengths, max_steps)
    np.testing.assert_array_equal(gx_returns, ref_returns[0])
    np.testing.assert_array_equal(ref_returns, ref_returns[0])


@pytest.mark.parametrize("game", sorted(MINATAR_GAMES))
def test_spaces_match_reference(game):
    env = MinAtar(game, sticky_action_prob=STICKY)
    ref = minatar.Environment(game)
    assert env.observation_shape == tuple(ref.state_shape())
    assert env.num_actions == len(ref.minimal_action_set())
    # Index i of our action space is the reference's full-set action minimal[i].
    np.testing.assert_array_equal(np.asarray(env.gymnax_env.action_set), ref.minimal_action_set())
    assert env.observation_dtype == jnp.float32
    assert env.num_tabular_states is None
    state = env.reset(jax.random.key(0), env.default_params)
    obs = env.observe(state, env.default_params)
    chex.assert_shape(obs, env.observation_shape)
    chex.assert_type(obs, jnp.float32)
    assert set(np.unique(np.asarray(obs))) <= {0.0, 1.0}


@pytest.fixture(scope="module")
def breakout_rollout():
    env = MinAtar("breakout", sticky_action_prob=STICKY)
    params = env.default_params
    num_envs, length = 4, 64

    @jax.jit
    def run(key):
        k_reset, k_run = jax.random.split(key)
        state = reset_envs(k_reset, env, params, num_envs)
        policy = lambda obs: jnp.zeros((obs.shape[0], env.num_actions))
        return collect(k_run, env, policy, state, params, length)

    return env, run(jax.random.key(3))


def test_collect_under_jit(breakout_rollout):
    env, (rollout, state) = breakout_rollout
    chex.assert_shape(rollout.obs, (65, 4, 10, 10, 4))
    chex.assert_type(rollout.obs, jnp.float32)
    chex.assert_shape([rollout.actions, rollout.rewards, rollout.dones, rollout.episode_returns], (64, 4))
    assert int(jnp.max(rollout.actions)) < env.num_actions
    assert int(jnp.sum(rollout.dones)) >= 4  # random Breakout episodes last ~10 steps
    chex.assert_shape(state.episode_return, (4,))


def test_episode_return_tracks_rewards_and_resets(breakout_rollout):
    _, (rollout, _) = breakout_rollout
    rewards, dones, ep_returns = map(np.asarray, (rollout.rewards, rollout.dones, rollout.episode_returns))
    checked = 0
    for e in range(rewards.shape[1]):
        ends = np.flatnonzero(dones[:, e])
        # Episodes wholly inside the rollout: between consecutive ends.
        for start, end in zip(ends[:-1] + 1, ends[1:]):
            np.testing.assert_allclose(ep_returns[end, e], rewards[start : end + 1, e].sum())
            checked += 1
    assert checked >= 4
    assert rewards.sum() > 0  # some episode scored, so the sums are not trivially zero


def test_auto_reset_and_truncation():
    env = MinAtar("freeway")  # Freeway never terminates: only the time limit ends it
    params = env.default_params.replace(max_steps_in_episode=7)

    def _step(state, key):
        state, reward, done, info = env.step(key, state, jnp.int32(1), params)
        return state, (done, info["terminated"], state.inner.time, state.episode_return)

    run = jax.jit(lambda s: jax.lax.scan(_step, s, jax.random.split(jax.random.key(1), 21)))
    _, (done, terminated, time, ep_return) = run(env.reset(jax.random.key(0), params))
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(done)), [6, 13, 20])
    assert not bool(jnp.any(terminated))
    np.testing.assert_array_equal(np.asarray(time)[np.asarray(done)], 0)  # already reset
    np.testing.assert_array_equal(np.asarray(ep_return)[np.asarray(done)], 0.0)
    assert int(env.max_episode_steps(params)) == 7


def test_sticky_actions_repeat_the_previous_action():
    """With probability 1 every step repeats the initial no-op: the paddle never moves."""
    params = MinAtar("breakout").default_params

    def paddle_columns(env):
        def _step(state, key):
            state, *_ = env.step(key, state, jnp.int32(2), params)  # always "right"
            return state, jnp.argmax(env.observe(state, params)[9, :, 0])

        state = env.reset(jax.random.key(0), params)
        return np.asarray(jax.lax.scan(_step, state, jax.random.split(jax.random.key(1), 5))[1])

    env = MinAtar("breakout", sticky_action_prob=STICKY)
    start = int(jnp.argmax(env.observe(env.reset(jax.random.key(0), params), params)[9, :, 0]))
    np.testing.assert_array_equal(paddle_columns(MinAtar("breakout", sticky_action_prob=1.0)), start)
    assert paddle_columns(MinAtar("breakout", sticky_action_prob=0.0))[-1] > start


def test_default_is_the_papers_protocol_without_sticky_actions():
    assert MinAtar("breakout").sticky_action_prob == 0.0 and STICKY == 0.1


def test_static_and_validation():
    assert hash(MinAtar("breakout")) == hash(MinAtar("breakout"))
    with pytest.raises(ValueError, match="unknown MinAtar game"):
        MinAtar("pong")
    with pytest.raises(ValueError, match="sticky_action_prob"):
        MinAtar("breakout", sticky_action_prob=1.5)
