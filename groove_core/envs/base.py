"""The one small interface every environment in groove_core implements.

Functional, gymnax-style: ``params`` is a pytree (for Grid-World, the level φ), so a
batch of different levels vmaps. Steps reset automatically when an episode ends.
Implementations are frozen dataclasses, hashable, so they can be static jit arguments.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp


class Environment(Protocol):
    num_actions: int
    observation_shape: tuple[int, ...]  # () for tabular integer observations
    observation_dtype: Any
    num_tabular_states: int | None  # table rows for tabular agents, else None

    def reset(self, key: jax.Array, params: Any) -> Any:
        """Initial env state of a new episode."""

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any):
        """``(next_state, reward, done, info)``; ``info["episode_return"]`` is the return of
        the episode that ended (valid where ``done``), ``info["terminated"]`` whether it
        ended by termination rather than by its time limit. ``next_state`` is already
        reset where ``done``."""

    def observe(self, state: Any, params: Any) -> jax.Array:
        """The agent's observation of ``state``."""

    def max_episode_steps(self, params: Any) -> jax.Array:
        """Upper bound on an episode's length (for evaluation loops)."""


class AutoResetEnv:
    """Auto-reset and episode-return bookkeeping around ``step_env``/``reset_env``, as
    gymnax's base class does, written once for every in-jit environment here (Grid-World,
    MinAtar, the gymnax adapter).

    A subclass's state is a pytree with an ``episode_return`` field, and it implements

        reset_env(key, params) -> state
        step_env(key, state, action, params) -> (state, reward, terminated, truncated)

    `step` then adds the reward to the running return, reports the finished episode's
    return in ``info``, and resets where the episode ended. `step_keys` splits a step's
    key into the transition's and the reset's (an env with a deterministic reset may
    reuse one); `carry_over` says what a reset state keeps from the last one.
    """

    def step_keys(self, key):
        """``(transition key, reset key)``."""
        return tuple(jax.random.split(key))

    def carry_over(self, fresh, last):
        """The reset state after an episode that ended in ``last`` (default: ``fresh``)."""
        return fresh

    def reset(self, key, params):
        return self.reset_env(key, params).replace(episode_return=jnp.zeros((), jnp.float32))

    def step(self, key, state, action, params):
        k_step, k_reset = self.step_keys(key)
        last, reward, terminated, truncated = self.step_env(k_step, state, action, params)
        reward = jnp.asarray(reward, jnp.float32)
        terminated = jnp.asarray(terminated, bool)
        done = terminated | jnp.asarray(truncated, bool)
        episode_return = state.episode_return + reward
        last = last.replace(episode_return=episode_return)
        fresh = self.carry_over(self.reset(k_reset, params), last)
        next_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, last)
        return next_state, reward, done, {"episode_return": episode_return, "terminated": terminated}
