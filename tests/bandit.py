"""A one-state bandit that A2C's, PPO's and LPG's sign tests share: an update rule whose
sign is flipped lowers the return it must raise."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.rules import optim


def bandit_rollout(agent, params, key, num_envs=64):
    """A one-state bandit over the agent's 5 actions (action 1 pays 1, the rest 0), one
    step per episode."""
    from groove_core.rollout import Rollout

    obs = jnp.zeros((2, num_envs), jnp.int32)
    logits = agent.apply(params, obs[0]).logits
    actions = jax.random.categorical(key, logits)[None]
    rewards = (actions == 1).astype(jnp.float32)
    from groove_core.agents.distributions import log_prob

    return Rollout(obs=obs, actions=actions, rewards=rewards, dones=jnp.ones_like(rewards, bool),
                   log_probs=log_prob(logits, actions[0])[None], episode_returns=rewards)


def bandit_return(rule, updates=10):
    """P(action 1) of a tabular agent after ``updates`` A2C/PPO updates on the bandit."""
    agent = make_agent("tabular", GridWorld("tabular"))
    params = agent.init(jax.random.PRNGKey(0), jnp.zeros((1,), jnp.int32))
    opt_state = optim.init_state(rule, params)
    for i in range(updates):
        rollout = bandit_rollout(agent, params, jax.random.PRNGKey(i))
        params, opt_state, _ = optim.update(rule, jax.random.PRNGKey(100 + i), agent, params, opt_state, rollout)
    return float(jax.nn.softmax(agent.apply(params, jnp.zeros((1,), jnp.int32)).logits)[0, 1])
