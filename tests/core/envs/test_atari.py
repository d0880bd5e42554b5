"""Atari on ale-py's vector env (host side), the training loop around it, and human
normalisation against the packaged reference scores."""

from __future__ import annotations

import gymnasium as gym
import ale_py
import jax
import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest
from ale_py import roms

from groove_core.agents.networks import AgentOutput, NatureCNNAgent
from groove_core.envs.atari import FRAMESKIP, MAX_EPISODE_FRAMES, STICKY_ACTION_PROB, AtariVecEnv, train_on_atari
from groove_core.envs.atari_scores import ale_id, atari57_games, human_normalized, reference_scores
from groove_core.rules.a2c import A2C
from groove_core.rules import optim
from groove_core.rules.optim import NetworkOptimizer


def _run(env: AtariVecEnv, actions):
    """Reset, then step through ``actions`` [T, E]; stacked outputs plus the first obs."""
    first = env.reset()
    out = [env.step(a) for a in actions]
    obs, rewards, dones, finished = (np.stack(x) for x in zip(*out))
    return first, obs, rewards, dones, finished


def test_protocol_defaults():
    env = AtariVecEnv("breakout", 2, seed=0)
    assert (env.sticky_action_prob, env.max_episode_frames) == (0.25, 108_000)
    assert (STICKY_ACTION_PROB, FRAMESKIP, MAX_EPISODE_FRAMES) == (0.25, 4, 108_000)
    assert env.num_actions == 4  # Breakout's minimal set: no-op, fire, right, left
    env.close()


def test_shapes_and_dtypes():
    with AtariVecEnv("breakout", 2, seed=0) as env:
        rng = np.random.default_rng(0)
        first, obs, rewards, dones, finished = _run(env, rng.integers(env.num_actions, size=(6, 2)))
    assert first.shape == (2, 84, 84, 4) and first.dtype == np.uint8
    assert obs.shape == (6, 2, 84, 84, 4) and obs.dtype == np.uint8
    assert rewards.dtype == np.float32 and dones.dtype == bool and finished.dtype == np.float32
    assert np.all(np.isnan(finished[~dones]))
    assert first.max() > 0  # frames are not blank


def test_frames_are_stacked_channel_last_oldest_first():
    """One step shifts the stack by one frame: obs[t+1][..., :3] == obs[t][..., 1:]."""
    with AtariVecEnv("breakout", 2, seed=0) as env:
        rng = np.random.default_rng(1)
        first, obs, _, dones, _ = _run(env, rng.integers(env.num_actions, size=(30, 2)))
    assert not dones.any()
    frames = np.concatenate([first[None], obs])
    np.testing.assert_array_equal(frames[1:, ..., :3], frames[:-1, ..., 1:])
    assert np.any(frames[1:, ..., 3] != frames[:-1, ..., 3])  # and the newest frame changes


def test_frameskip_is_four_emulator_frames_per_step():
    with AtariVecEnv("breakout", 2, seed=0) as env:
        env.reset()
        for step in range(1, 6):
            env.step(np.zeros(2, np.int32))
            np.testing.assert_array_equal(env.last_info["frame_number"], FRAMESKIP * step)


def test_sticky_actions_are_on():
    """Breakout is deterministic given its actions. With the same action sequence in two
    differently seeded envs, they stay identical without sticky actions, and diverge with
    them (only the seeded sticky draws differ)."""
    actions = np.repeat(np.random.default_rng(2).integers(4, size=(100, 1)), 2, axis=1)

    def diverged(**options):
        with AtariVecEnv("breakout", 2, seed=0, **options) as env:
            _, obs, *_ = _run(env, actions)
        return bool(np.any(obs[:, 0] != obs[:, 1]))

    assert not diverged(sticky_action_prob=0.0)
    assert diverged()


def test_episodes_are_truncated_at_the_frame_cap():
    # No FIRE, so Breakout's ball never launches: only the cap (200 frames = 50 steps) ends it.
    with AtariVecEnv("breakout", 2, seed=0, max_episode_frames=200) as env:
        first, obs, rewards, dones, finished = _run(env, np.zeros((60, 2), np.int32))
    np.testing.assert_array_equal(np.flatnonzero(dones[:, 0]), [49])
    np.testing.assert_array_equal(dones[:, 0], dones[:, 1])
    np.testing.assert_array_equal(finished[49], 0.0)
    np.testing.assert_array_equal(obs[49], first)  # the same step returns the reset frames


def test_episodes_end_and_report_raw_scores():
    """Random Space Invaders scores 5+ points per alien: reported rewards and episode scores
    are unclipped game scores, and an episode's score is the sum of its rewards."""
    with AtariVecEnv("space_invaders", 2, seed=0, max_episode_frames=400) as env:
        rng = np.random.default_rng(3)
        _, _, rewards, dones, finished = _run(env, rng.integers(env.num_actions, size=(250, 2)))
    assert rewards.max() > 1.0
    checked = 0
    for e in range(2):
        starts = np.concatenate([[0], np.flatnonzero(dones[:, e])[:-1] + 1])
        for start, end in zip(starts, np.flatnonzero(dones[:, e])):
            assert finished[end, e] == rewards[start : end + 1, e].sum()
            checked += 1
    assert checked >= 4 and np.nanmax(finished) > 1.0


def test_unknown_game_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown Atari game"):
        AtariVecEnv("Breakout", 1, seed=0)


class _UniformAgent(nn.Module):
    """A parameter-light agent (uniform policy) so the probe below costs little per step."""

    num_actions: int

    @nn.compact
    def __call__(self, obs):
        bias = self.param("policy", nn.initializers.zeros, (self.num_actions,))
        batch = obs.shape[:-3]
        zeros = jnp.zeros(batch)
        return AgentOutput(logits=jnp.broadcast_to(bias, batch + bias.shape), y=zeros[..., None], value=zeros)


class _ProbeRule:
    """A stand-in update rule that leaves the agent alone (every network's rate 0) and
    reports what it was given."""

    opt = NetworkOptimizer(policy_lr=0.0, value_lr=0.0, y_lr=0.0)

    def prepare(self, key, agent, agent_params, rollout, meta_params=None):
        return optim.one_batch((rollout, meta_params))

    def loss(self, agent_params, agent, batch):
        rollout, meta_params = batch
        metrics = {
            "obs_shape": jnp.array(rollout.obs.shape),
            "obs_is_uint8": jnp.array(rollout.obs.dtype == jnp.uint8),
            "max_abs_reward": jnp.max(jnp.abs(rollout.rewards)),
            "num_dones": jnp.sum(rollout.dones),
            "max_episode_return": jnp.max(rollout.episode_returns),
            "log_probs": rollout.log_probs,
            "meta_params": meta_params,
        }
        return jnp.zeros(()), metrics


def test_training_loop_builds_rollouts_with_clipped_rewards():
    result = train_on_atari(
        "space_invaders", _UniformAgent(num_actions=6), _ProbeRule(), num_updates=1, num_envs=2,
        rollout_len=120, seed=0, meta_params=jnp.float32(7.0), env_options={"max_episode_frames": 200},
    )
    m = result["metrics"]
    np.testing.assert_array_equal(m["obs_shape"], [121, 2, 84, 84, 4])
    assert m["obs_is_uint8"]
    np.testing.assert_allclose(m["log_probs"], np.log(1 / 6), rtol=1e-6)  # uniform over 6 actions
    assert m["num_dones"] == 4  # two 50-step episodes per env, the third still running
    assert m["max_abs_reward"] <= 1.0  # learning sees clipped rewards
    assert m["meta_params"] == 7.0
    assert result["returns"].shape == (4,)
    assert result["returns"].max() > 1.0 and m["max_episode_return"] == result["returns"].max()  # raw scores
    assert result["env_steps"] == 240


def test_end_to_end_a2c_with_nature_cnn():
    agent = NatureCNNAgent(num_actions=4)
    rule = A2C(opt=NetworkOptimizer("adam", 5e-4, 5e-4))
    result = train_on_atari(
        "breakout", agent, rule, num_updates=4, num_envs=2, rollout_len=8, seed=1,
        env_options={"max_episode_frames": 64},  # 16-step episodes, so some finish
    )
    assert result["curve"].shape == (4,)
    assert result["returns"].shape == (4,)  # 32 steps per env: two episodes each
    assert np.isfinite(result["curve"][1]) and np.isfinite(result["curve"][3])
    assert all(np.isfinite(float(v)) for v in jax.tree.leaves(result["metrics"]))
    fresh = agent.init(jax.random.split(jax.random.key(1))[1], jnp.zeros((2, 84, 84, 4), jnp.uint8))
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), result["agent_params"], fresh)
    assert max(jax.tree.leaves(moved)) > 0.0  # the rule did update the agent


def test_atari57_table():
    games = atari57_games()
    assert len(games) == 57 == len(set(games))
    assert set(games) <= set(roms.get_all_rom_ids())  # every name is an ale-py ROM id
    gym.register_envs(ale_py)
    assert all(ale_id(g) in gym.registry for g in games)
    assert ale_id("ms_pacman") == "ALE/MsPacman-v5"
    assert all(s.human > s.random for s in reference_scores().values())


def test_human_normalisation_against_hand_computed_values():
    # From the CSV: breakout random 1.7, human 30.5; pong random -20.7, human 14.6.
    assert human_normalized("breakout", 1.7) == pytest.approx(0.0)
    assert human_normalized("breakout", 30.5) == pytest.approx(1.0)
    assert human_normalized("breakout", 16.1) == pytest.approx(0.5)
    assert human_normalized("pong", 0.0) == pytest.approx(20.7 / 35.3)
    assert human_normalized("pong", 21.0) == pytest.approx(41.7 / 35.3)
    # skiing random -17098.1, human -4336.9
    assert human_normalized("skiing", -10717.5) == pytest.approx(0.5)
    np.testing.assert_allclose(human_normalized("breakout", np.array([1.7, 59.3])), [0.0, 2.0])
    with pytest.raises(ValueError, match="no reference scores"):
        human_normalized("Breakout", 1.0)
