"""A batch of agent lifetimes as one pytree, and the records that start them over.

A lifetime is one agent (θ, its optimiser states, its envs) living on one level for
``length`` agent updates. Each meta-step advances every lifetime by K updates (inside the
meta-gradient); lifetimes whose age reaches their length have *ended*: their final policy
is evaluated, and they restart with fresh θ ~ p(θ) on levels the curriculum hands out
(a `Restarts` record).

Rows are *global*: row r of a run is the same lifetime whichever learner holds it, and
every per-row random draw is ``fold_in(key, r)``. A learner holding rows
``offset … offset+B−1`` therefore draws exactly what one batch of all rows would, and
nobody has to precompute or ship per-row keys.

Lifetimes are staggered: at the start lifetime i is given an initial age of
``i / L`` of its length, so its first generation is shorter and endings spread evenly
over meta-steps instead of arriving all at once (a defect of the reference). Such a
shortened first generation is marked ``full = False``: it trains η like any other, but it
is not an equal-budget comparison with an antagonist trained for the level's whole
lifetime.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from groove_core.lpg import meta
from groove_core.records import Restarts


@struct.dataclass
class Lifetimes:
    agents: meta.AgentState  # [B, ...]
    levels: Any  # [B, ...] environment params (Grid-World: Level)
    level_ids: jax.Array  # int32 [B]; identity of each level in the curriculum
    age: jax.Array  # int32 [B]; agent updates done in this lifetime
    length: jax.Array  # int32 [B]; agent updates this lifetime lasts
    full: jax.Array  # bool [B]; began at age 0 (False: a staggered first generation)

    @property
    def size(self) -> int:
        return self.age.shape[0]


def row_keys(key, rows):
    """Per-row keys ``fold_in(key, r)`` for global rows ``rows`` (int [n])."""
    return jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.asarray(rows, jnp.uint32))


def _fresh_agents(keys, levels, env, agent, rule, cfg):
    return jax.vmap(lambda k, lv: meta.init_agent_state(k, env, agent, rule, lv, cfg))(keys, levels)


def lifetime_lengths(lifetime, num_inner_updates: int):
    """Agent updates a lifetime lasts on levels whose ``lifetime`` field is given: that
    rounded up to a whole number of meta-steps (a meta-step advances K updates), at least
    one. numpy in, numpy out; JAX arrays otherwise."""
    xp = np if isinstance(lifetime, np.ndarray) else jnp
    k = num_inner_updates
    return xp.maximum((lifetime + k - 1) // k, 1) * k


def _lengths(levels, num_inner_updates: int) -> jax.Array:
    return lifetime_lengths(levels.lifetime, num_inner_updates)


def init(key, levels, level_ids, env, agent, rule, cfg: meta.MetaConfig, stagger: bool = True) -> Lifetimes:
    """All L rows of a run, fresh on ``levels`` ([L, ...]); staggered unless ``stagger``
    is False. Row r's agent comes from ``fold_in(key, r)``."""
    num = level_ids.shape[0]
    length = _lengths(levels, cfg.num_inner_updates)
    if stagger:
        k = cfg.num_inner_updates
        age = (jnp.arange(num) * length // num) // k * k
    else:
        age = jnp.zeros(num, jnp.int32)
    return Lifetimes(
        agents=_fresh_agents(row_keys(key, jnp.arange(num)), levels, env, agent, rule, cfg),
        levels=levels,
        level_ids=level_ids.astype(jnp.int32),
        age=age.astype(jnp.int32),
        length=length.astype(jnp.int32),
        full=age == 0,
    )


def advance(eta, lifetimes: Lifetimes, key, rows, env, agent, rule, cfg: meta.MetaConfig):
    """K agent updates for every lifetime (global rows ``rows`` [B]), driven by η, and the
    meta-gradient *summed* over them.

    Returns ``(grad_sum, lifetimes, metrics, ended)``: per-lifetime metrics [B] and a bool
    [B] mask of lifetimes that reached their length (their agents are still the final
    ones: evaluate them, then `restart`).
    """
    grad, agents, metrics = meta.summed_meta_gradient(
        eta, lifetimes.agents, lifetimes.levels, row_keys(key, rows), env, agent, rule, cfg
    )
    age = lifetimes.age + cfg.num_inner_updates
    lifetimes = lifetimes.replace(agents=agents, age=age)
    return grad, lifetimes, metrics, age >= lifetimes.length


def restart(lifetimes: Lifetimes, restarts: Restarts, offset, env, agent, rule, cfg) -> Lifetimes:
    """Apply the entries of ``restarts`` whose global rows fall in this batch (rows
    ``offset … offset+B−1``): fresh agents (row r's from ``fold_in(restarts.key, r)``) on
    the new levels, age 0. Other entries, and padding, change nothing."""
    size = lifetimes.size
    local = restarts.rows - offset
    ok = restarts.valid & (local >= 0) & (local < size)
    fresh = _fresh_agents(row_keys(restarts.key, restarts.rows), restarts.levels, env, agent, rule, cfg)
    # Entries not applied write out of range, which mode="drop" turns into no-ops.
    at = jnp.where(ok, local, size)

    def put(old, new):
        return old.at[at].set(jnp.asarray(new).astype(old.dtype), mode="drop")

    return Lifetimes(
        agents=jax.tree.map(put, lifetimes.agents, fresh),
        levels=jax.tree.map(put, lifetimes.levels, restarts.levels),
        level_ids=put(lifetimes.level_ids, restarts.level_ids),
        age=put(lifetimes.age, jnp.zeros_like(restarts.level_ids)),
        length=put(lifetimes.length, _lengths(restarts.levels, cfg.num_inner_updates)),
        full=put(lifetimes.full, jnp.ones_like(restarts.valid)),
    )
