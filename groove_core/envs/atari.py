"""Atari 2600 on the host: ale-py's vector env, and a training loop around it.

Unlike the other environments, Atari cannot run inside jit: the emulator steps on the
host (ale-py's C++ threads) and only the agent's policy and the update rule are jitted.

Protocol (ALE v5, Machado et al. 2018, with the usual DQN frame preprocessing):
sticky actions with probability 0.25, frameskip 4 (max-pooled over the last two frames),
the game's minimal action set, 84×84 greyscale frames stacked 4 deep, episodes capped at
108,000 frames (27,000 agent steps), full episodes (a lost life does not end one), no
no-op starts and no automatic FIRE on reset. Scores are reported unclipped, as game
scores; `train_on_atari` clips rewards to [-1, 1] for learning only.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np
from ale_py import roms
from ale_py.vector_env import AtariVectorEnv
from gymnasium.vector import AutoresetMode

from groove_core.host_loop import ReturnTracker, train_on_host

STICKY_ACTION_PROB = 0.25
FRAMESKIP = 4
MAX_EPISODE_FRAMES = 108_000
FRAME_SIZE = 84
FRAME_STACK = 4
OBSERVATION_SHAPE = (FRAME_SIZE, FRAME_SIZE, FRAME_STACK)


class AtariVecEnv:
    """``num_envs`` copies of one game, reset automatically in the step that ends an episode.

    Sub-environment i is seeded with ``seed + i``. The keyword arguments exist so tests
    can contrast the protocol with other settings; leave them alone otherwise.
    """

    def __init__(
        self,
        game: str,
        num_envs: int,
        seed: int,
        *,
        sticky_action_prob: float = STICKY_ACTION_PROB,
        max_episode_frames: int = MAX_EPISODE_FRAMES,
        num_threads: int = 0,
    ):
        if game not in roms.get_all_rom_ids():
            raise ValueError(f"unknown Atari game {game!r}; expected an ale-py ROM id such as 'breakout'")
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.game = game
        self.num_envs = num_envs
        self.seed = seed
        self.sticky_action_prob = sticky_action_prob
        self.max_episode_frames = max_episode_frames
        self._env = AtariVectorEnv(
            game,
            num_envs,
            num_threads=num_threads,
            repeat_action_probability=sticky_action_prob,
            frameskip=FRAMESKIP,
            max_num_frames_per_episode=max_episode_frames,  # counted in emulator frames
            full_action_space=False,
            img_height=FRAME_SIZE,
            img_width=FRAME_SIZE,
            grayscale=True,
            stack_num=FRAME_STACK,
            maxpool=True,
            noop_max=0,
            episodic_life=False,
            reward_clipping=False,
            use_fire_reset=False,
            # The step that ends an episode already returns the next episode's first
            # observation, which is the `Rollout` convention (obs[t+1] is a reset).
            autoreset_mode=AutoresetMode.SAME_STEP,
        )
        self.num_actions = int(self._env.single_action_space.n)
        self.observation_shape = OBSERVATION_SHAPE
        self.observation_dtype = np.uint8
        self._returns = ReturnTracker(num_envs)
        self.last_info: dict[str, np.ndarray] = {}

    def reset(self) -> np.ndarray:
        """Start every sub-environment afresh: obs uint8 [E, 84, 84, 4]."""
        obs, self.last_info = self._env.reset(seed=self.seed)
        self._returns.reset()
        return _channel_last(obs)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One agent step (4 frames) in every sub-environment.

        ``actions``: int [E], indices into the minimal action set. Returns ``(obs uint8
        [E, 84, 84, 4], reward float32 [E] (raw game score), done bool [E], finished
        float32 [E])``, where ``finished`` is the unclipped score of the episode that ended
        in this step and NaN where none did. Where ``done``, ``obs`` already belongs to
        the next episode.
        """
        actions = np.asarray(actions, np.int32).reshape(self.num_envs)
        obs, reward, terminated, truncated, self.last_info = self._env.step(actions)
        done = np.logical_or(terminated, truncated)
        return _channel_last(obs), reward.astype(np.float32), done, self._returns.add(reward, done)

    def close(self):
        self._env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _channel_last(obs: np.ndarray) -> np.ndarray:
    # ale-py stacks frames in front ([E, 4, 84, 84], oldest first); agents take channel-last.
    return np.ascontiguousarray(np.moveaxis(obs, 1, -1))


def train_on_atari(
    game: str,
    agent,
    rule,
    num_updates: int,
    num_envs: int,
    rollout_len: int,
    seed: int,
    meta_params: Any = None,
    env_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train a fresh ``agent`` on ``game`` with update ``rule`` for ``num_updates`` updates.

    Each update collects ``rollout_len`` steps in each of ``num_envs`` envs with the current
    policy (actions sampled, jitted), then applies the rule with the jitted
    ``rules.optim.update`` (driven by ``meta_params`` for a learned rule). Rewards are
    clipped to [-1, 1] for learning; the returns reported are raw game scores.
    ``env_options`` go to `AtariVecEnv` (tests use them to shorten episodes; the
    protocol's defaults are meant otherwise).

    Returns a dict: ``returns`` float32 [N], the score of every episode finished, in order;
    ``curve`` float32 [num_updates], the mean score of the episodes finished during each
    update (NaN where none did); ``env_steps`` (agent steps; frames are 4×), ``agent_params``,
    ``metrics`` (the last update's) and ``steps_per_second`` (wall clock, compile included).
    """
    env = AtariVecEnv(game, num_envs, seed, **(env_options or {}))
    start = time.perf_counter()
    try:
        out = train_on_host(env, env.reset(), agent, rule, meta_params, jax.random.key(seed), num_updates=num_updates,
                            rollout_len=rollout_len, reward_transform=lambda r: np.clip(r, -1.0, 1.0))
    finally:
        env.close()
    env_steps = num_updates * rollout_len * num_envs
    return {**out, "env_steps": env_steps, "steps_per_second": env_steps / (time.perf_counter() - start)}
