"""MinAtar meta-test games behind the common `Environment` interface, inside jit.

The dynamics are gymnax's JAX port of MinAtar (Young & Tian 2019); the `minatar` package is
the reference it is checked against (tests/core/envs/test_minatar.py). Two things are added on
top of gymnax:

- the running episode return, kept in the state so ``info["episode_return"]`` reports
  the finished episode's return as every env here does;
- optional sticky actions. The reference package repeats the previous action with
  probability 0.1 (its default); gymnax's port does not, and the GROOVE paper's MinAtar
  numbers come from gymnax's ports, so the default here is none (``STICKY_ACTION_PROB``
  0: gymnax's own dynamics, the paper's protocol). ``sticky_action_prob=0.1`` gives the
  reference package's; the parity test runs with it. As in the reference, the previous
  action carries over into the next episode (no-op before the first).

Actions are indices into each game's *minimal* action set (Breakout: no-op, left,
right); the reference's raw interface takes the six-action full set. ``params`` are
gymnax's env params (`MinAtar.default_params`), whose ``max_steps_in_episode`` caps an
episode: 1000 steps, 2500 for Freeway (the reference has no cap except Freeway's own
2500-step clock). Observations are float32 [10, 10, C] of 0/1 feature planes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import gymnax
import jax
import jax.numpy as jnp
from flax import struct

from groove_core.envs.base import AutoResetEnv

# Lower-case game name -> gymnax environment id.
MINATAR_GAMES = {
    "asterix": "Asterix-MinAtar",
    "breakout": "Breakout-MinAtar",
    "freeway": "Freeway-MinAtar",
    "space_invaders": "SpaceInvaders-MinAtar",
}

STICKY_ACTION_PROB = 0.0  # the paper's protocol (gymnax's ports); 0.1 is the `minatar` package's default
REFERENCE_STICKY_ACTION_PROB = 0.1  # the reference `minatar.Environment`'s default


@functools.lru_cache(maxsize=None)
def _gymnax_env(game: str):
    # gymnax.make builds a fresh object each call; caching keeps one per game so that its
    # jitted `step` (static in `self`) compiles once.
    env, _ = gymnax.make(MINATAR_GAMES[game])
    return env


@struct.dataclass
class MinAtarState:
    inner: Any  # gymnax's env state for the game
    last_action: jax.Array  # int32 []; minimal-set index a sticky step repeats
    episode_return: jax.Array  # float32 []; undiscounted return so far this episode


@dataclasses.dataclass(frozen=True)
class MinAtar(AutoResetEnv):
    """One MinAtar game; hashable, so it can be a static jit argument."""

    game: str
    sticky_action_prob: float = STICKY_ACTION_PROB

    def __post_init__(self):
        if self.game not in MINATAR_GAMES:
            raise ValueError(f"unknown MinAtar game {self.game!r}; choose from {', '.join(MINATAR_GAMES)}")
        if not 0.0 <= self.sticky_action_prob <= 1.0:
            raise ValueError(f"sticky_action_prob must lie in [0, 1], got {self.sticky_action_prob}")

    @property
    def gymnax_env(self):
        return _gymnax_env(self.game)

    @property
    def default_params(self):
        return self.gymnax_env.default_params

    @property
    def num_actions(self) -> int:
        return int(self.gymnax_env.num_actions)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.gymnax_env.observation_space(self.default_params).shape)

    @property
    def observation_dtype(self):
        return jnp.float32

    @property
    def num_tabular_states(self) -> int | None:
        return None

    def step_keys(self, key):
        # As gymnax's own `step` draws them, after the sticky-action draw: key →
        # (sticky, step), step → (transition, reset).
        return key, jax.random.split(jax.random.split(key)[1])[1]

    def reset_env(self, key: jax.Array, params: Any) -> MinAtarState:
        _, inner = self.gymnax_env.reset_env(key, params)
        return MinAtarState(
            inner=inner,
            last_action=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((), jnp.float32),
        )

    def carry_over(self, fresh: MinAtarState, last: MinAtarState) -> MinAtarState:
        # As in the reference, the previous action carries over into the next episode.
        return fresh.replace(last_action=last.last_action)

    def step_env(self, key: jax.Array, state: MinAtarState, action: jax.Array, params: Any):
        """One transition of gymnax's dynamics, with sticky actions; no reset."""
        k_sticky, k_step = jax.random.split(key)
        action = jnp.asarray(action, jnp.int32)
        sticky = jax.random.uniform(k_sticky) < self.sticky_action_prob
        action = jnp.where(sticky, state.last_action, action)
        env = self.gymnax_env
        _, inner, reward, terminated, _ = env.step_env(jax.random.split(k_step)[0], state.inner, action, params)
        truncated = env.is_truncated(inner, params)
        return state.replace(inner=inner, last_action=action), reward, terminated, truncated

    def observe(self, state: MinAtarState, params: Any) -> jax.Array:
        """float32 [10, 10, C] feature planes."""
        return self.gymnax_env.get_obs(state.inner, params).astype(jnp.float32)

    def max_episode_steps(self, params: Any) -> jax.Array:
        return jnp.asarray(params.max_steps_in_episode, jnp.int32)
