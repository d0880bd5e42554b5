"""Small hand-built levels, and a rollout on one, shared by tests of the update rules."""

import jax
import jax.numpy as jnp

from groove_core.envs.gridworld import MAX_OBJECTS, MAX_SIZE
from groove_core.envs.levels import handcrafted_level


def corner_level():
    """4×4: a +1 goal in the far corner, a −1 trap; both end the episode. Optimum 1."""
    c = lambda r, k: r * MAX_SIZE + k  # noqa: E731
    pad = MAX_OBJECTS - 2
    f = lambda xs: jnp.asarray(list(xs) + [0.0] * pad, jnp.float32)  # noqa: E731
    return handcrafted_level("sparse").replace(
        height=jnp.int32(4),
        width=jnp.int32(4),
        start=jnp.int32(c(0, 0)),
        obj_cell=jnp.asarray([c(3, 3), c(3, 0)] + [0] * pad, jnp.int32),
        obj_reward=f([1.0, -1.0]),
        obj_p_terminate=f([1.0, 1.0]),
        obj_p_respawn=f([0.0, 0.0]),
        max_steps=jnp.int32(12),
    )


def dense_rollout(env, agent, noise: float):
    """``(params, rollout)``: a tabular agent whose tables are perturbed by ``noise`` (so
    advantages and log-probs are not all alike) and its 6-step rollout in 8 envs of the
    handcrafted ``dense`` level."""
    from groove_core.evaluation.returns import agent_policy
    from groove_core.rollout import collect, reset_envs

    level = handcrafted_level("dense")
    params = agent.init(jax.random.PRNGKey(0), jnp.zeros((1,), jnp.int32))
    params = jax.tree.map(lambda p: p + noise * jax.random.normal(jax.random.PRNGKey(1), p.shape), params)
    state = reset_envs(jax.random.PRNGKey(2), env, level, 8)
    rollout, _ = collect(jax.random.PRNGKey(3), env, agent_policy(agent, params), state, level, 6)
    return params, rollout
