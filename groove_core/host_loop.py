"""The host-side training loop shared by the environments that step outside jit (ALE's
vector env, gymnasium vector envs): the policy and the update rule are jitted, the
environment steps on the host.

A host vector env here is anything with ``num_envs`` and ``step(actions int [E]) ->
(obs [E, ...], reward float32 [E], done bool [E], finished float32 [E])``, where
``finished`` is the return of the episode that ended at that step (NaN where none did)
and, where ``done``, ``obs`` already belongs to the next episode (the `Rollout`
convention). `ReturnTracker` adds the running returns to an env that lacks them.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.agents import distributions
from groove_core.rollout import Rollout
from groove_core.rules import optim


class ReturnTracker:
    """Running episode returns of E host envs: `add` a step's rewards and done flags,
    get that step's finished returns (NaN where no episode ended)."""

    def __init__(self, num_envs: int):
        self._returns = np.zeros(num_envs, np.float64)

    def reset(self) -> None:
        self._returns[:] = 0.0

    def add(self, reward, done) -> np.ndarray:
        self._returns += reward
        finished = np.where(done, self._returns, np.nan).astype(np.float32)
        self._returns[done] = 0.0
        return finished


def train_on_host(venv, obs, agent, rule, meta_params, key, *, num_updates: int, rollout_len: int,
                  reward_transform: Callable[[np.ndarray], np.ndarray] | None = None,
                  on_update: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Train a fresh ``agent`` by ``rule`` (η = ``meta_params``) from the first observation
    ``obs`` of ``venv``: each update collects ``rollout_len`` steps of every env with the
    current policy (actions sampled, jitted), then applies the jitted update.
    ``reward_transform`` changes what the rule learns from (e.g. Atari's clip), never the
    returns reported.

    Returns ``returns`` float32 [N] (every finished episode, in order: by step, then env),
    ``curve`` float32 [num_updates] (mean return of the episodes finished during each update;
    NaN where none did), ``agent_params`` and ``metrics`` (the last update's).
    """
    num_envs = venv.num_envs
    key, k_init = jax.random.split(key)
    agent_params = agent.init(k_init, jnp.asarray(obs))
    opt_state = optim.init_state(rule, agent_params)

    @jax.jit
    def act(agent_params, key, obs):
        key, k_act = jax.random.split(key)
        return (key, *distributions.sample(k_act, agent.apply(agent_params, obs).logits))

    @jax.jit
    def update(key, agent_params, opt_state, rollout, meta_params):
        return optim.update(rule, key, agent, agent_params, opt_state, rollout, meta_params)

    obs_buf = np.zeros((rollout_len + 1, num_envs) + np.shape(obs)[1:], np.asarray(obs).dtype)
    actions = np.zeros((rollout_len, num_envs), np.int32)
    rewards = np.zeros((rollout_len, num_envs), np.float32)
    dones = np.zeros((rollout_len, num_envs), bool)
    log_probs = np.zeros((rollout_len, num_envs), np.float32)
    finished = np.zeros((rollout_len, num_envs), np.float32)
    returns, curve, metrics = [], np.full(num_updates, np.nan, np.float32), {}
    for u in range(num_updates):
        for t in range(rollout_len):
            obs_buf[t] = obs
            key, action, log_prob = act(agent_params, key, jnp.asarray(obs))
            actions[t], log_probs[t] = np.asarray(action), np.asarray(log_prob)
            obs, rewards[t], dones[t], finished[t] = venv.step(actions[t])
        obs_buf[rollout_len] = obs
        ended = finished[dones]  # row-major over (t, env): the order episodes finished in
        returns.extend(ended.tolist())
        if ended.size:
            curve[u] = ended.mean()
        learn = rewards if reward_transform is None else reward_transform(rewards)
        rollout = Rollout(
            obs=jnp.asarray(obs_buf), actions=jnp.asarray(actions), rewards=jnp.asarray(learn, jnp.float32),
            dones=jnp.asarray(dones), log_probs=jnp.asarray(log_probs),
            episode_returns=jnp.asarray(np.where(dones, finished, 0.0)),
        )
        key, k_update = jax.random.split(key)
        agent_params, opt_state, metrics = update(k_update, agent_params, opt_state, rollout, meta_params)
        if on_update is not None:
            on_update(u)
    jax.block_until_ready(agent_params)
    return {"returns": np.asarray(returns, np.float32), "curve": curve, "agent_params": agent_params,
            "metrics": jax.device_get(metrics)}
