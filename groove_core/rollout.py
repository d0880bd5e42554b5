"""Collecting a fixed-length rollout from a batch of parallel environments.

Every update rule (A2C, PPO, LPG) learns from the same `Rollout`; environments keep
running across rollouts (episodes span update boundaries), resetting automatically.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from groove_core.agents import distributions


@struct.dataclass
class Rollout:
    obs: jax.Array  # [T + 1, E, *obs_shape]; the last row is the bootstrap observation
    actions: jax.Array  # int32 [T, E]
    rewards: jax.Array  # float32 [T, E]
    dones: jax.Array  # bool [T, E]; the episode ended after this step (obs[t+1] is a reset)
    log_probs: jax.Array  # float32 [T, E]; behaviour policy log π(a_t|s_t)
    episode_returns: jax.Array  # float32 [T, E]; return of the episode that ended, where dones


def reset_envs(key: jax.Array, env, params, num_envs: int):
    """``num_envs`` fresh env states for one level/params (leading axis E)."""
    return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)


def collect(
    key: jax.Array,
    env,
    policy_logits: Callable[[jax.Array], jax.Array],
    env_state: Any,
    params: Any,
    length: int,
) -> tuple[Rollout, Any]:
    """Roll ``length`` steps in each parallel env, sampling actions from ``policy_logits``.

    ``env_state`` has a leading env axis E; ``params`` is shared by all E envs.
    ``policy_logits`` maps a batch of observations [E, ...] to logits [E, A].
    Returns the rollout and the env state to continue from.
    """
    num_envs = jax.tree.leaves(env_state)[0].shape[0]
    observe = jax.vmap(env.observe, in_axes=(0, None))
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def _env_step(state, k):
        k_act, k_env = jax.random.split(k)
        obs = observe(state, params)
        logits = policy_logits(obs)
        action, log_prob = distributions.sample(k_act, logits)
        state, reward, done, info = step(jax.random.split(k_env, num_envs), state, action, params)
        return state, (obs, action, reward, done, log_prob, info["episode_return"])

    env_state, (obs, actions, rewards, dones, log_probs, ep_returns) = jax.lax.scan(
        _env_step, env_state, jax.random.split(key, length)
    )
    last_obs = observe(env_state, params)
    rollout = Rollout(
        obs=jnp.concatenate([obs, last_obs[None]], axis=0),
        actions=actions.astype(jnp.int32),
        rewards=rewards.astype(jnp.float32),
        dones=dones,
        log_probs=log_probs,
        episode_returns=ep_returns.astype(jnp.float32),
    )
    return rollout, env_state


def gae(rewards, values, dones, gamma: float, lam: float):
    """Generalised advantage estimates and λ-returns, computed backwards in time.

    rewards, dones: [T, ...]; values: [T + 1, ...] (last row bootstraps). An episode end
    cuts the bootstrap (Grid-World's time is not observed, so truncation is treated as
    termination, as the reference does).
    """
    discounts = gamma * (1.0 - dones.astype(jnp.float32))

    def _backward(carry, x):
        r, d, v, v_next = x
        delta = r + d * v_next - v
        carry = delta + d * lam * carry
        return carry, carry

    _, adv = jax.lax.scan(
        _backward,
        jnp.zeros_like(values[0]),
        (rewards, discounts, values[:-1], values[1:]),
        reverse=True,
    )
    return adv, adv + values[:-1]
