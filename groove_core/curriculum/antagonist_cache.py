"""A cache of antagonist returns, keyed by level id.

V_φ(antagonist) does not depend on η, so each level's antagonist (A2C) is trained once
per seed and its return folded into a running mean here; regret then costs one lookup.
The cache is a fixed-capacity slot table (a pytree, so it jits and checkpoints): a slot
holds one id with its mean, the runs folded in (``count``) and the runs asked for
(``planned``: folded in or still training).

Asking and folding are two steps, because on a cluster the runs train on other actors
while the run goes on: `reserve` books the runs a hand-out asks for (it takes the slot,
ticks the LRU clock and raises ``planned``), and `fold` later adds their returns to
slots already booked, touching neither the clock nor any other slot. The next run a
replay asks for depends on ``planned``, never on a return, so the decision is made at
once; and since a fold changes only its own id's mean and count, folding late (or not
at all, for a level pruned meanwhile) leaves the cache exactly as folding at once
would. When a new id finds the table full, the least recently reserved entry goes.
`prune` drops ids that no longer matter (not stored in the buffer, not in flight); with
``capacity >=`` buffer capacity + lifetimes in flight and a prune before each reserve,
nothing live is ever evicted.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class AntagonistCache:
    ids: jax.Array  # int32 [C]; -1 where empty
    mean: jax.Array  # float32 [C]; running mean of the antagonist's return
    count: jax.Array  # int32 [C]; returns folded in
    planned: jax.Array  # int32 [C]; runs asked for: folded in or still training
    last_update: jax.Array  # int32 [C]; clock at the last reserve, for eviction
    clock: jax.Array  # int32 []; reserves made so far

    @property
    def capacity(self) -> int:
        return self.ids.shape[-1]


def init(capacity: int) -> AntagonistCache:
    if capacity < 1:
        raise ValueError("capacity must be >= 1")
    zeros = jnp.zeros(capacity, jnp.int32)
    return AntagonistCache(ids=jnp.full(capacity, -1, jnp.int32), mean=jnp.zeros(capacity, jnp.float32),
                           count=zeros, planned=zeros, last_update=zeros, clock=jnp.zeros((), jnp.int32))


def _reserve_one(cache: AntagonistCache, level_id, runs) -> AntagonistCache:
    hit = cache.ids == level_id
    has = jnp.any(hit)
    empty = cache.ids < 0
    # Existing entry, else the first empty slot, else the least recently reserved.
    victim = jnp.argmin(jnp.where(empty, -1, cache.last_update))
    slot = jnp.where(has, jnp.argmax(hit), victim)
    ok = (level_id >= 0) & (runs > 0)
    tick = cache.clock + 1
    target = jnp.where(ok, slot, cache.capacity)  # out of range: dropped
    return AntagonistCache(
        ids=cache.ids.at[target].set(level_id, mode="drop"),
        mean=cache.mean.at[target].set(jnp.where(has, cache.mean[slot], 0.0), mode="drop"),
        count=cache.count.at[target].set(jnp.where(has, cache.count[slot], 0), mode="drop"),
        planned=cache.planned.at[target].set(jnp.where(has, cache.planned[slot], 0) + runs, mode="drop"),
        last_update=cache.last_update.at[target].set(tick, mode="drop"),
        clock=jnp.where(ok, tick, cache.clock),
    )


def reserve(cache: AntagonistCache, ids, runs) -> AntagonistCache:
    """Book ``runs`` (int [n]) antagonist runs for each of ``ids`` (int [n]), in order.
    Entries with a negative id or no runs change nothing, which lets callers pad."""
    ids = jnp.asarray(ids, jnp.int32).reshape(-1)
    runs = jnp.asarray(runs, jnp.int32).reshape(-1)
    return jax.lax.scan(lambda c, x: (_reserve_one(c, *x), None), cache, (ids, runs))[0]


def _fold_one(cache: AntagonistCache, level_id, ret) -> AntagonistCache:
    hit = (cache.ids == level_id) & (level_id >= 0)
    slot = jnp.argmax(hit)
    ok = jnp.any(hit) & jnp.isfinite(ret)
    count = cache.count[slot] + 1
    mean = cache.mean[slot] + (ret - cache.mean[slot]) / count.astype(jnp.float32)
    target = jnp.where(ok, slot, cache.capacity)
    return cache.replace(mean=cache.mean.at[target].set(mean, mode="drop"),
                         count=cache.count.at[target].set(count, mode="drop"))


def fold(cache: AntagonistCache, ids, returns) -> AntagonistCache:
    """Fold antagonist returns (float [n]) into the booked entries of ``ids`` (int [n]),
    in order, so one id may appear several times (several seeds). An id without an entry
    (pruned since it was booked), a negative id or a non-finite return is skipped."""
    ids = jnp.asarray(ids, jnp.int32).reshape(-1)
    returns = jnp.asarray(returns, jnp.float32).reshape(-1)
    return jax.lax.scan(lambda c, x: (_fold_one(c, *x), None), cache, (ids, returns))[0]


def _slots(cache: AntagonistCache, ids):
    ids = jnp.asarray(ids, jnp.int32)
    hit = (cache.ids[None, :] == ids[..., None]) & (ids[..., None] >= 0)  # [n, C]
    return jnp.any(hit, axis=-1), jnp.argmax(hit, axis=-1)


def lookup(cache: AntagonistCache, ids) -> tuple[jax.Array, jax.Array]:
    """``(mean float32 [n], count int32 [n])`` of the returns folded in; a missing id
    (or one with nothing folded in yet) gives (NaN, 0)."""
    has, slot = _slots(cache, ids)
    count = jnp.where(has, cache.count[slot], 0)
    return jnp.where(count > 0, cache.mean[slot], jnp.nan), count


def planned(cache: AntagonistCache, ids) -> jax.Array:
    """int32 [n]: runs asked for each of ``ids`` so far (0 for a missing id)."""
    has, slot = _slots(cache, ids)
    return jnp.where(has, cache.planned[slot], 0)


def prune(cache: AntagonistCache, keep_ids) -> AntagonistCache:
    """Empty every entry whose id is not in ``keep_ids`` (int [k]; -1 entries ignored)."""
    keep = jnp.sort(jnp.asarray(keep_ids, jnp.int32).reshape(-1))
    if keep.shape[0] == 0:
        return init(cache.capacity).replace(clock=cache.clock)
    pos = jnp.clip(jnp.searchsorted(keep, cache.ids), 0, keep.shape[0] - 1)
    kept = (cache.ids >= 0) & (keep[pos] == cache.ids)
    return cache.replace(
        ids=jnp.where(kept, cache.ids, -1),
        mean=jnp.where(kept, cache.mean, 0.0),
        count=jnp.where(kept, cache.count, 0),
        planned=jnp.where(kept, cache.planned, 0),
        last_update=jnp.where(kept, cache.last_update, 0),
    )
