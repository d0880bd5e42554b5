"""Prioritized Level Replay (Jiang et al. 2021) as a pure-JAX level buffer.

`LevelSampler` is a stateless, hashable set of hyperparameters; the buffer itself is a
`BufferState` pytree, and every method returns a new one, so the buffer jits, vmaps,
checkpoints and tests like any other array tree. It is generic over the level pytree:
`init` takes one template level and allocates ``capacity`` copies of it.

Replay samples from P = (1 − ρ)·P_S + ρ·P_C over the filled slots, where
  P_S(i) ∝ h(S_i)^(1/β), h = 1/rank (ties share a rank) or h = max(S, 0);
  P_C(i) ∝ c − C_i, c = the buffer's episode count, C_i = when level i last played.

Two defects of the reference implementation are ruled out by construction here:
  * only levels that arrived with a finite score are ever stored, so an unscored level
    can never be replayed (new levels are handed out by `hand_out` but enter the
    buffer only when `report` brings their score);
  * replay draws from the rank/staleness distribution above, never a deterministic top-k.

And one of the rank prioritisation itself: at β = 0.1, P_S ∝ rank^(−10) puts about 90 % of
the mass on the top level, so many concurrent lifetimes would train on one level. A replay
therefore draws only from stored levels that no current lifetime holds (the buffer keeps
every row's level id, ``live_ids``), and the levels replayed together are distinct; fresh
levels fill any shortfall.

Level identity is an integer id: `hand_out` gives fresh levels fresh ids from
``next_id``; a stored level keeps the id it arrived with (the antagonist cache is keyed
by it). Two levels are the *same* when every leaf of the pytree is equal.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

PRIORITISATIONS = ("rank", "proportional")
RANK_AMONG = ("stored", "eligible")
_INT_MAX = jnp.iinfo(jnp.int32).max


@struct.dataclass
class BufferState:
    levels: Any  # level pytree, every leaf with a leading [capacity] axis
    scores: jax.Array  # float32 [capacity]; meaningless where not filled
    last_played: jax.Array  # int32 [capacity]; episode count when last scored or handed out
    filled: jax.Array  # bool [capacity]
    ids: jax.Array  # int32 [capacity]; level id, -1 where empty
    episode_count: jax.Array  # int32 []; c: lifetimes reported (each insert/update ticks it)
    next_id: jax.Array  # int32 []; the id `hand_out` gives the next fresh level
    live_ids: jax.Array  # int32 [L]; the level id each current lifetime (global row) holds, -1: none

    @property
    def capacity(self) -> int:
        return self.scores.shape[-1]


def num_filled(state: BufferState) -> jax.Array:
    return jnp.sum(state.filled.astype(jnp.int32), axis=-1)


def staleness(state: BufferState) -> jax.Array:
    """c − C_i for filled slots, 0 elsewhere; int32 [capacity]."""
    return jnp.where(state.filled, state.episode_count - state.last_played, 0)


def get_level(state: BufferState, index) -> Any:
    """The stored level(s) at ``index`` (a scalar or an [n] array of slots)."""
    return jax.tree.map(lambda leaf: leaf[index], state.levels)


def level_matches(levels: Any, level: Any) -> jax.Array:
    """bool [capacity]: slot holds exactly ``level`` (every leaf equal)."""
    cap = jax.tree.leaves(levels)[0].shape[0]

    def _leaf_eq(stored, x):
        return jnp.all((stored == jnp.asarray(x, stored.dtype)).reshape(cap, -1), axis=1)

    return jax.tree.reduce(jnp.logical_and, jax.tree.map(_leaf_eq, levels, level), jnp.ones(cap, bool))


def _normalise_log_weights(log_w: jax.Array, support: jax.Array) -> jax.Array:
    """Softmax of ``log_w`` over ``support``; uniform over ``support`` when no weight is
    positive (e.g. every proportional score ≤ 0); all zeros when ``support`` is empty."""
    finite = support & jnp.isfinite(log_w)
    top = jnp.max(jnp.where(finite, log_w, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    w = jnp.where(finite, jnp.exp(log_w - top), 0.0)
    w = jnp.where(jnp.sum(w) > 0, w, support.astype(jnp.float32))
    return w / jnp.maximum(jnp.sum(w), 1e-30)


def _as_slot(result):
    state, slot = result
    return state, jnp.asarray(slot, jnp.int32)


def _set_where(arr: jax.Array, index: jax.Array, value, do: jax.Array) -> jax.Array:
    # Writing to slot ``capacity`` (out of range) with mode="drop" is a no-op, so a
    # conditional write stays a single fixed-shape scatter.
    cap = arr.shape[0]
    return arr.at[jnp.where(do, index, cap)].set(value, mode="drop")


@dataclasses.dataclass(frozen=True)
class LevelSampler:
    """PLR hyperparameters; methods are pure functions of a `BufferState`.

    ``min_fill``: replay is allowed once this many levels are stored — an ``int`` is a
    count, a ``float`` in [0, 1] a fraction of ``capacity``; at least one level always (a
    run sets it to its number of lifetimes: `metatrain.CurriculumConfig`).
    ``temperature`` is β, ``staleness_coef`` is ρ. These defaults are the runs' own (the
    run's config takes them from here): the GROOVE paper's capacity 4000 and replay 0.5,
    PLR's rank prioritisation and ρ = 0.1, and β = 1, not PLR's Procgen 0.1. Measured on a
    cpu-preset run (docs/studies/curriculum_defaults.md, "Rank temperature β"), rank^(−10) puts the replay
    mass on the top few levels, which are then in flight and excluded, and what is left is
    so small that the staleness term decides (1/Σp² ≈ 113 of 162 candidates, the top level
    1.8 %); β = 1 keeps a clear preference for high-regret levels among those not in
    flight (1/Σp² ≈ 38, the top level 10 %) without concentrating on one (β = 0.3: 37 %).
    """

    capacity: int = 4000
    replay_prob: float = 0.5
    min_fill: float | int = 0.0
    prioritisation: str = "rank"
    temperature: float = 1.0
    staleness_coef: float = 0.1
    duplicate_check: bool = True
    # Which levels a replay's P_S and P_C are computed over: every stored level, the levels in
    # flight then dropped and the rest renormalised ("stored", the runs so far), or only the
    # eligible ones ("eligible"). At β = 0.1 the first turns replay into staleness sampling
    # whenever the top level is in flight (measured: docs/studies/curriculum_defaults.md, "Where the replay
    # ranks its levels"); the second keeps PLR's meaning of β and ρ among the levels it may draw.
    rank_among: str = "stored"

    def __post_init__(self):
        if not (isinstance(self.capacity, int) and self.capacity >= 1):
            raise ValueError("capacity must be an integer >= 1")
        if not 0.0 <= self.replay_prob <= 1.0:
            raise ValueError("replay_prob must be in [0, 1]")
        if isinstance(self.min_fill, bool) or not isinstance(self.min_fill, (int, float)):
            raise ValueError("min_fill must be an int count or a float fraction")
        if isinstance(self.min_fill, int) and not 0 <= self.min_fill <= self.capacity:
            raise ValueError("min_fill as a count must be in [0, capacity]")
        if isinstance(self.min_fill, float) and not 0.0 <= self.min_fill <= 1.0:
            raise ValueError("min_fill as a fraction must be in [0, 1]")
        if self.prioritisation not in PRIORITISATIONS:
            raise ValueError(f"prioritisation must be one of {', '.join(PRIORITISATIONS)}")
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise ValueError("temperature must be a finite number > 0")
        if not 0.0 <= self.staleness_coef <= 1.0:
            raise ValueError("staleness_coef must be in [0, 1]")
        if self.rank_among not in RANK_AMONG:
            raise ValueError(f"rank_among must be one of {', '.join(RANK_AMONG)}")

    @property
    def min_fill_count(self) -> int:
        n = self.min_fill if isinstance(self.min_fill, int) else math.ceil(self.min_fill * self.capacity)
        return max(1, n)

    # -- construction ---------------------------------------------------------------

    def init(self, template_level: Any, num_lifetimes: int = 0) -> BufferState:
        """An empty buffer for levels shaped like ``template_level``, with an in-flight
        record of ``num_lifetimes`` rows (none held yet)."""
        cap = self.capacity
        levels = jax.tree.map(
            lambda x: jnp.zeros((cap,) + jnp.shape(x), jnp.asarray(x).dtype), template_level
        )
        return BufferState(
            levels=levels,
            scores=jnp.zeros(cap, jnp.float32),
            last_played=jnp.zeros(cap, jnp.int32),
            filled=jnp.zeros(cap, bool),
            ids=jnp.full(cap, -1, jnp.int32),
            episode_count=jnp.zeros((), jnp.int32),
            next_id=jnp.zeros((), jnp.int32),
            live_ids=jnp.full(num_lifetimes, -1, jnp.int32),
        )

    # -- writing ----------------------------------------------------------------------

    def _eviction_slot(self, state: BufferState) -> jax.Array:
        # Lowest score; among equal lowest, the stalest; then the lowest slot. A total
        # order, so which level leaves is a function of the history alone.
        lowest = jnp.min(jnp.where(state.filled, state.scores, jnp.inf))
        tied = state.filled & (state.scores == lowest)
        return jnp.argmin(jnp.where(tied, state.last_played, _INT_MAX))

    def insert(self, state: BufferState, level: Any, score, level_id) -> tuple[BufferState, jax.Array]:
        """Offer a scored level. Returns ``(state, slot)``, slot = -1 when not stored.

        A level already stored (same contents) has its score replaced and keeps its id.
        Otherwise it takes the first empty slot, or, when full, replaces the lowest-scored
        level if it scores strictly higher (so incumbents win ties). Non-finite scores
        are refused. Every call is one reported episode: it ticks ``episode_count``.
        """
        score = jnp.asarray(score, jnp.float32)
        level_id = jnp.asarray(level_id, jnp.int32)
        tick = state.episode_count + 1
        if self.duplicate_check:
            dup = state.filled & level_matches(state.levels, level)
            has_dup = jnp.any(dup)
            dup_slot = jnp.argmax(dup)
        else:
            has_dup, dup_slot = jnp.bool_(False), jnp.int32(0)
        empty = ~state.filled
        has_empty = jnp.any(empty)
        victim = self._eviction_slot(state)
        slot = jnp.where(has_dup, dup_slot, jnp.where(has_empty, jnp.argmax(empty), victim)).astype(jnp.int32)
        write = jnp.isfinite(score) & (has_dup | has_empty | (score > state.scores[victim]))
        # A duplicate's contents are equal, so rewriting them is harmless; its id stays.
        new_id = jnp.where(has_dup, state.ids[slot], level_id)
        levels = jax.tree.map(
            lambda buf, x: _set_where(buf, slot, jnp.asarray(x, buf.dtype), write), state.levels, level
        )
        state = state.replace(
            levels=levels,
            scores=_set_where(state.scores, slot, score, write),
            last_played=_set_where(state.last_played, slot, tick, write),
            filled=_set_where(state.filled, slot, True, write),
            ids=_set_where(state.ids, slot, new_id, write),
            episode_count=tick,
            # Ids a caller chose itself must never be handed out again as fresh ones.
            next_id=jnp.maximum(state.next_id, level_id + 1),
        )
        return state, jnp.where(write, slot, -1)

    def update_score(self, state: BufferState, index, score, level_id) -> tuple[BufferState, jax.Array]:
        """New score for the stored level at ``index``, if it still holds ``level_id``.

        The id check matters because a replayed level can be evicted while its lifetime
        runs; then nothing is written and the result is False (use `report`, which
        re-offers it). Ticks ``episode_count`` and resets the level's staleness.
        """
        index = jnp.asarray(index, jnp.int32)
        score = jnp.asarray(score, jnp.float32)
        tick = state.episode_count + 1
        in_range = (index >= 0) & (index < self.capacity)
        safe = jnp.clip(index, 0, self.capacity - 1)
        ok = in_range & state.filled[safe] & (state.ids[safe] == level_id) & jnp.isfinite(score)
        state = state.replace(
            scores=_set_where(state.scores, safe, score, ok),
            last_played=_set_where(state.last_played, safe, tick, ok),
            episode_count=tick,
        )
        return state, ok

    def report(self, state: BufferState, level: Any, score, level_id) -> tuple[BufferState, jax.Array]:
        """The end of one lifetime: update the level's score if its id is stored, else
        offer it with `insert`. Returns ``(state, slot or -1)``. What the loop calls."""
        found = state.filled & (state.ids == level_id)
        slot = jnp.argmax(found).astype(jnp.int32)

        def _update(st):
            st, ok = self.update_score(st, slot, score, level_id)
            return st, jnp.where(ok, slot, -1)

        return jax.lax.cond(
            jnp.any(found), _update, lambda st: self.insert(st, level, score, level_id), state
        )

    def _scan(self, fn, state, levels, ids, scores, valid):
        n = scores.shape[0]
        valid = jnp.ones(n, bool) if valid is None else valid

        def _one(st, x):
            level, level_id, score, ok = x
            # A branch, not a select of two whole buffers: padding (most of a list that
            # holds every row, of which a few ended) then costs next to nothing.
            return jax.lax.cond(ok, lambda s: _as_slot(fn(s, level, score, level_id)),
                                lambda s: (s, jnp.int32(-1)), st)

        return jax.lax.scan(_one, state, (levels, ids, scores, valid))

    def insert_batch(self, state, levels, scores, level_ids, valid=None):
        """`insert` for each of n levels in order ([n, ...], [n], [n]); rows where
        ``valid`` (bool [n]) is False change nothing. Returns ``(state, slots [n])``."""
        return self._scan(lambda st, lv, s, i: self.insert(st, lv, s, i), state, levels, level_ids, scores, valid)

    def report_batch(self, state, levels, scores, level_ids, valid=None):
        """`report` for each of n ended lifetimes in order; see `insert_batch`."""
        return self._scan(lambda st, lv, s, i: self.report(st, lv, s, i), state, levels, level_ids, scores, valid)

    # -- reading ----------------------------------------------------------------------

    def score_probabilities(self, state: BufferState) -> jax.Array:
        """P_S, float32 [capacity]."""
        if self.prioritisation == "rank":
            masked = jnp.where(state.filled, state.scores, -jnp.inf)
            # Competition ranking: 1 + number of stored levels scoring strictly higher,
            # so equal scores get equal probability whatever their slots.
            higher = self.capacity - jnp.searchsorted(jnp.sort(masked), masked, side="right")
            log_h = -jnp.log((higher + 1).astype(jnp.float32))
        else:
            log_h = jnp.log(jnp.maximum(state.scores, 0.0))
        return _normalise_log_weights(log_h / self.temperature, state.filled)

    def staleness_probabilities(self, state: BufferState) -> jax.Array:
        """P_C, float32 [capacity]; uniform over stored levels while none is stale."""
        return _normalise_log_weights(jnp.log(staleness(state).astype(jnp.float32)), state.filled)

    def sample_probabilities(self, state: BufferState) -> jax.Array:
        """P = (1 − ρ) P_S + ρ P_C, float32 [capacity]; sums to 1 over filled slots, is 0
        on empty ones (all zeros while the buffer is empty)."""
        rho = self.staleness_coef
        return (1.0 - rho) * self.score_probabilities(state) + rho * self.staleness_probabilities(state)

    def replay_ready(self, state: BufferState) -> jax.Array:
        return num_filled(state) >= self.min_fill_count

    def sample_replay(self, key: jax.Array, state: BufferState, shape=()) -> jax.Array:
        """Slot(s) drawn from `sample_probabilities`; -1 while the buffer is empty."""
        p = self.sample_probabilities(state)
        # Inverse-CDF sampling: one cumsum, then a binary search per draw (Gumbel-max
        # would draw capacity × n uniforms). A zero-probability slot never holds the first
        # CDF value above u; clipping to the last positive slot covers float round-off.
        cdf = jnp.cumsum(p)
        u = jax.random.uniform(key, shape) * cdf[-1]
        last = self.capacity - 1 - jnp.argmax((p > 0)[::-1])
        idx = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), last)
        return jnp.where(num_filled(state) > 0, idx, -1).astype(jnp.int32)

    def eligible(self, state: BufferState) -> jax.Array:
        """bool [capacity]: stored levels that no current lifetime holds (their ids are
        not in ``live_ids``): the levels a replay may draw."""
        live = jnp.sort(state.live_ids)
        if live.shape[0] == 0:
            return state.filled
        pos = jnp.clip(jnp.searchsorted(live, state.ids), 0, live.shape[0] - 1)
        return state.filled & (live[pos] != state.ids)

    def replay_distribution(self, state: BufferState) -> jax.Array:
        """What a replay draws from, float32 [capacity], over the `eligible` levels; all
        zeros when none is eligible. ``rank_among`` "stored": `sample_probabilities`
        restricted to them and renormalised; "eligible": P_S and P_C computed over them
        alone, then mixed."""
        eligible = self.eligible(state)
        if self.rank_among == "eligible":
            return self.sample_probabilities(state.replace(filled=eligible))
        p = jnp.where(eligible, self.sample_probabilities(state), 0.0)
        return p / jnp.maximum(jnp.sum(p), 1e-30)

    def hand_out(self, key, state: BufferState, generate: Callable[[jax.Array], Any], rows, active):
        """Levels for the lifetimes that start over at global rows ``rows`` (int [P], a
        padded list; only entries where ``active`` (bool [P]) count).

        Each such row replays w.p. ``replay_prob`` once ``min_fill`` levels are stored, or
        takes a fresh level from ``generate(key) -> level``. The rows' old levels leave
        the in-flight set first. A replay draws from `replay_distribution` — stored levels
        that no current lifetime holds — and the levels replayed in one call are
        distinct (successive sampling without replacement, by Gumbel-top-k); when fewer
        are eligible than rows want them, the rest take fresh levels. The row-wise draws
        (replay or not, the fresh level) are ``fold_in(key, row)``, so they do not depend
        on how the list is padded.

        Fresh levels get ids ``next_id, next_id + 1, ...`` and are *not* stored: they
        enter the buffer when `report` brings their score. Replayed levels count as just
        played (staleness 0). The handed-out ids become the rows' ``live_ids``.

        Returns ``(state, levels [P, ...], replayed bool [P], ids int32 [P], info)``;
        inactive entries have ``replayed`` False and id −1. ``info``: the replay
        distribution's effective number of levels 1/Σp² and its number of candidates.
        """
        rows = jnp.asarray(rows, jnp.int32)
        n = rows.shape[0]
        live_rows = jnp.where(active, rows, state.live_ids.shape[0])
        state = state.replace(live_ids=state.live_ids.at[live_rows].set(-1, mode="drop"))
        k_decide, k_slot, k_new = jax.random.split(key, 3)
        u = jax.vmap(lambda r: jax.random.uniform(jax.random.fold_in(k_decide, r)))(rows)
        want = active & self.replay_ready(state) & (u < self.replay_prob)
        p = self.replay_distribution(state)
        # Gumbel-top-k: the first k slots of an ordering by log p + Gumbel noise are k
        # successive draws without replacement from p.
        noisy = jnp.where(p > 0, jnp.log(p) + jax.random.gumbel(k_slot, p.shape), -jnp.inf)
        k = min(n, self.capacity)
        top, order = jax.lax.top_k(noisy, k)
        rank = jnp.clip(jnp.cumsum(want.astype(jnp.int32)) - 1, 0, k - 1)
        replayed = want & (jnp.cumsum(want.astype(jnp.int32)) <= k) & jnp.isfinite(top[rank])
        slots = order[rank]
        fresh = jax.vmap(lambda r: generate(jax.random.fold_in(k_new, r)))(rows)
        stored = get_level(state, slots)

        def _pick(a, b):
            return jnp.where(replayed.reshape((n,) + (1,) * (a.ndim - 1)), a, b)

        levels = jax.tree.map(_pick, stored, fresh)
        is_new = active & ~replayed
        new_ids = state.next_id + jnp.cumsum(is_new.astype(jnp.int32)) - 1
        ids = jnp.where(replayed, state.ids[slots], jnp.where(is_new, new_ids, -1)).astype(jnp.int32)
        info = {"replay_effective_levels": 1.0 / jnp.maximum(jnp.sum(p * p), 1e-30) * (jnp.sum(p) > 0),
                "replay_candidates": jnp.sum((p > 0).astype(jnp.int32))}
        state = state.replace(
            last_played=_set_where(state.last_played, slots, state.episode_count, replayed),
            next_id=state.next_id + jnp.sum(is_new.astype(jnp.int32)),
            live_ids=state.live_ids.at[live_rows].set(ids, mode="drop"),
        )
        return state, levels, replayed, ids, info
