"""A batch of agent lifetimes as one pytree.

A lifetime is one agent (θ, its optimiser states, its envs) living on one level for
``length`` agent updates. Each meta-step advances every lifetime by K updates (inside the
meta-gradient); lifetimes whose age reaches their length have *ended*: their final policy
is evaluated, and they restart with fresh θ ~ p(θ) on levels passed in by the caller.

Lifetimes are staggered: at the start lifetime i is given an initial age of
``i / L`` of its length, so its first generation is shorter and endings spread evenly
over meta-steps instead of arriving all at once (a defect of the reference).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from groove_core.lpg import meta


@struct.dataclass
class Lifetimes:
    agents: meta.AgentState  # [L, ...]
    levels: Any  # [L, ...] environment params (Grid-World: Level)
    level_ids: jax.Array  # int32 [L]; identity of each level in the curriculum
    age: jax.Array  # int32 [L]; agent updates done in this lifetime
    length: jax.Array  # int32 [L]; agent updates this lifetime lasts

    @property
    def size(self) -> int:
        return self.age.shape[0]


def _fresh_agents(keys, levels, env, agent, rule, cfg):
    return jax.vmap(lambda k, lv: meta.init_agent_state(k, env, agent, rule, lv, cfg))(keys, levels)


def lifetime_lengths(lifetime, num_inner_updates: int):
    """Agent updates a lifetime lasts on levels whose ``lifetime`` field is given: that
    rounded up to a whole number of meta-steps (a meta-step advances K updates), at least
    one. numpy in, numpy out (the coordinator's host-side copy of the lifetimes); JAX
    arrays otherwise."""
    xp = np if isinstance(lifetime, np.ndarray) else jnp
    k = num_inner_updates
    return xp.maximum((lifetime + k - 1) // k, 1) * k


def _lengths(levels, num_inner_updates: int) -> jax.Array:
    return lifetime_lengths(levels.lifetime, num_inner_updates)


def init(key, levels, level_ids, env, agent, rule, cfg: meta.MetaConfig, stagger: bool = True) -> Lifetimes:
    """L fresh lifetimes on ``levels`` ([L, ...]); staggered unless ``stagger`` is False."""
    num = level_ids.shape[0]
    length = _lengths(levels, cfg.num_inner_updates)
    if stagger:
        k = cfg.num_inner_updates
        age = (jnp.arange(num) * length // num) // k * k
    else:
        age = jnp.zeros(num, jnp.int32)
    return Lifetimes(
        agents=_fresh_agents(jax.random.split(key, num), levels, env, agent, rule, cfg),
        levels=levels,
        level_ids=level_ids.astype(jnp.int32),
        age=age.astype(jnp.int32),
        length=length.astype(jnp.int32),
    )


def advance(eta, lifetimes: Lifetimes, key, env, agent, rule, cfg: meta.MetaConfig):
    """K agent updates for every lifetime, driven by η, and the meta-gradient.

    Returns ``(mean_grad, lifetimes, metrics, ended)``: per-lifetime metrics [L] and a
    bool [L] mask of lifetimes that reached their length (their agents are still the final
    ones; evaluate them (`MetaTrainer.evaluate_ended`), then `restart`).
    """
    keys = jax.random.split(key, lifetimes.size)
    grad, agents, metrics = meta.batched_meta_gradient(
        eta, lifetimes.agents, lifetimes.levels, keys, env, agent, rule, cfg
    )
    age = lifetimes.age + cfg.num_inner_updates
    lifetimes = lifetimes.replace(agents=agents, age=age)
    return grad, lifetimes, metrics, age >= lifetimes.length


def restart(key, lifetimes: Lifetimes, rows, valid, new_levels, new_ids, env, agent, rule, cfg) -> Lifetimes:
    """Restart the lifetimes at ``rows`` (int [P], a padded list: only entries where
    ``valid`` (bool [P]) is True count) with fresh agents on ``new_levels`` / ``new_ids``
    ([P, ...], entry j for row ``rows[j]``). Row r's fresh agent is drawn from entry r of
    ``split(key, L)`` whichever rows restart with it, so a learner holding a slice of the
    rows draws the same agent from the same key; only the P restarted rows are
    initialised."""
    keys = jax.random.split(key, lifetimes.size)[rows]
    fresh = _fresh_agents(keys, new_levels, env, agent, rule, cfg)
    # Padding entries write out of range, which mode="drop" turns into no-ops.
    at = jnp.where(valid, rows, lifetimes.size)

    def put(old, new):
        return old.at[at].set(new.astype(old.dtype), mode="drop")

    return Lifetimes(
        agents=jax.tree.map(put, lifetimes.agents, fresh),
        levels=jax.tree.map(put, lifetimes.levels, new_levels),
        level_ids=put(lifetimes.level_ids, new_ids),
        age=put(lifetimes.age, jnp.zeros_like(new_ids)),
        length=put(lifetimes.length, _lengths(new_levels, cfg.num_inner_updates)),
    )
