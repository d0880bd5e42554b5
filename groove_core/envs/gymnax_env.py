"""A gymnax environment behind groove_core's `Environment` interface, inside jit.

`AutoResetEnv` does the auto-reset and the episode return around gymnax's own
``reset_env``/``step_env``, as it does for the Grid-World and MinAtar, so `train_agent` and
the meta-test train on any gymnax environment with the same loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from groove_core.envs.base import AutoResetEnv


@struct.dataclass
class GymnaxState:
    inner: Any
    obs: jax.Array
    episode_return: jax.Array  # float32 []


@dataclasses.dataclass(frozen=True, eq=False)
class GymnaxEnv(AutoResetEnv):
    """A gymnax environment behind groove_core's `Environment` interface (params are the
    gymnax env params; ``info["episode_return"]`` is kept in the state)."""

    env: Any

    @property
    def default_params(self):
        return self.env.default_params

    @property
    def num_actions(self) -> int:
        return int(self.env.num_actions)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.env.observation_space(self.default_params).shape)

    observation_dtype = jnp.float32
    num_tabular_states = None

    def reset_env(self, key, params):
        obs, inner = self.env.reset_env(key, params)
        return GymnaxState(inner, jnp.asarray(obs, jnp.float32), jnp.zeros((), jnp.float32))

    def step_env(self, key, state, action, params):
        # gymnax's own `step` splits (transition, reset) the same way (`step_keys`).
        obs, inner, reward, terminated, _ = self.env.step_env(key, state.inner, action, params)
        truncated = self.env.is_truncated(inner, params)
        return GymnaxState(inner, jnp.asarray(obs, jnp.float32), state.episode_return), reward, terminated, truncated

    def observe(self, state, params):
        return state.obs

    def max_episode_steps(self, params):
        return jnp.asarray(params.max_steps_in_episode, jnp.int32)
