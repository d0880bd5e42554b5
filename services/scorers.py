"""The scorer pool: antagonist returns trained off the critical path, folded in in order.

V_φ(antagonist) of a level does not depend on η, so it can be trained the moment the
level is handed out, by `Scorer` actors, while the learners run the next meta-steps;
a lifetime lasts many meta-steps, so the score is normally there long before it is
needed. The cache it lands in (the core's `AntagonistCache`) is a deterministic
function of the *sequence* of refreshes (prune to the live ids, then fold in the fresh
levels' returns: the core's ``MetaTrainer.refresh_cache``), and its LRU clock makes the
order matter. So `ScoreBook` keeps the refreshes as a queue and applies them strictly
in the order they were made, each as soon as its returns are in (or when someone needs
them): a lookup waits only for the refreshes up to the last one that holds one of the
asked ids, and only if their returns are not ready yet; a snapshot applies everything.
Timing changes when the cache is updated, never what it holds when it is read, so a
run with scorers equals the single-process run and resumes exactly.

Each refresh is one job for one scorer, with the core's own batching and keys
(``MetaTrainer.antagonist_returns(key, fresh levels)``: the same padded batch, the same
key per level and seed), so the numbers are the core's, bit for bit. A scorer that dies
is replaced and its job run again (same key, same levels, same numbers).
"""

from __future__ import annotations

import collections
import dataclasses
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.curriculum import antagonist_cache
from groove_core.metatrain import MetaTrainConfig, MetaTrainer, _take, trainer_for


# Scorers run at this niceness: their work has many meta-steps of slack (a level's
# score is needed only when its lifetime ends), while the learners, the buffer and the
# coordinator are on every step's critical path. Where they share cores, the kernel then
# gives the critical path the CPU first; a scorer that falls behind still gets all of it
# the moment a lookup has to wait for it (everything else is then idle). The increment
# is on top of Ray's own worker niceness (15 on this Ray); the kernel caps it at 19.
SCORER_NICENESS = 10


class Scorer:
    """Trains antagonists: one job = the fresh levels of one refresh."""

    def __init__(self, cfg: MetaTrainConfig, niceness: int = 0):
        if niceness:
            os.nice(niceness)
        self.trainer = trainer_for(cfg)

    def ready(self) -> bool:
        return True

    def pid(self) -> int:
        return os.getpid()

    def score(self, key, levels) -> np.ndarray:
        """Antagonist returns of ``levels`` ([n, ...] → float32 [n]), mean over seeds."""
        return np.asarray(self.trainer.antagonist_returns(jnp.asarray(key), levels), np.float32)


def start_scorer(cfg: MetaTrainConfig, cpus: float):
    """A `Scorer` actor with ``cpus`` CPUs, at `SCORER_NICENESS`."""
    import ray

    from services.actors import actor_env

    cls = ray.remote(num_cpus=cpus, max_restarts=0, runtime_env={"env_vars": actor_env()})(Scorer)
    return cls.remote(cfg, SCORER_NICENESS)


class LocalPool:
    """Scores in this process, at once (tests, and a buffer without Ray scorers)."""

    def __init__(self, cfg: MetaTrainConfig):
        self._scorer = Scorer(cfg)

    def submit(self, key, levels):
        return self._scorer.score(key, levels)

    def ready(self, handle) -> bool:
        return True

    def result(self, handle, key, levels) -> np.ndarray:
        return handle


class RayPool:
    """Round-robin over `Scorer` actors; a job whose scorer died runs again on a new one."""

    def __init__(self, cfg: MetaTrainConfig, scorers: list, cpus: float):
        if not scorers:
            raise ValueError("a RayPool needs at least one scorer")
        self.cfg, self.cpus = cfg, cpus
        self.scorers = list(scorers)
        self._next = 0
        self.replaced = 0

    def submit(self, key, levels):
        i = self._next % len(self.scorers)
        self._next += 1
        return i, self.scorers[i].score.remote(key, levels)

    def ready(self, handle) -> bool:
        import ray

        done, _ = ray.wait([handle[1]], timeout=0)
        return bool(done)

    def result(self, handle, key, levels) -> np.ndarray:
        import ray

        i, ref = handle
        while True:
            try:
                return ray.get(ref)
            except ray.exceptions.RayActorError:
                try:
                    ray.kill(self.scorers[i])
                except Exception:  # already gone
                    pass
                self.scorers[i] = start_scorer(self.cfg, self.cpus)
                self.replaced += 1
                ref = self.scorers[i].score.remote(key, levels)


@dataclasses.dataclass
class _Refresh:
    seq: int
    keep: np.ndarray  # int32 [k]: ids that stay (stored + live)
    ids: np.ndarray | None  # int32 [f]: fresh levels scored by this refresh
    key: Any = None
    levels: Any = None  # [f, ...] the fresh levels (kept to rerun the job)
    handle: Any = None


class ScoreBook:
    """The antagonist cache of a run, with its refreshes queued in order (see the module
    docstring). ``pool`` is a `LocalPool` or a `RayPool`."""

    def __init__(self, trainer: MetaTrainer, pool, cache: antagonist_cache.AntagonistCache | None = None):
        self.trainer = trainer
        self.pool = pool
        self._cache = cache
        self._queue: collections.deque[_Refresh] = collections.deque()
        self._seq = 0
        self.waits = 0  # lookups that had to wait for a score (timing, not results)
        self.wait_s = 0.0  # seconds those lookups spent waiting

    def reset(self, cache) -> None:
        """Start from ``cache`` (a restored state); refreshes in flight are dropped."""
        self._cache = cache
        self._queue.clear()

    @property
    def in_flight(self) -> int:
        return sum(r.handle is not None for r in self._queue)

    def refresh(self, key, buffer_ids, live_ids, new_levels, new_ids, fresh) -> None:
        """The core's ``refresh_cache``, deferred: forget ids neither stored
        (``buffer_ids``) nor live (``live_ids``), then fold in the antagonist returns of
        the ``fresh`` (bool [n]) rows of ``new_levels``/``new_ids``. Returns at once; the
        fresh levels' scoring starts now."""
        keep = np.concatenate([np.asarray(buffer_ids), np.asarray(live_ids)]).astype(np.int32)
        fresh = np.asarray(fresh)
        r = _Refresh(self._seq, keep, None)
        self._seq += 1
        if self.trainer.needs_antagonist and fresh.any():
            idx = np.nonzero(fresh)[0]
            r.ids = np.asarray(new_ids)[idx].astype(np.int32)
            r.key, r.levels = np.asarray(key), jax.device_get(_take(new_levels, idx))
            r.handle = self.pool.submit(r.key, r.levels)
        self._queue.append(r)
        self._apply_ready()

    def lookup(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """``(mean [n], count [n])`` of ``ids`` as the core's cache would give them now,
        waiting only for the refreshes that bring them."""
        ids = np.asarray(ids)
        last = max((r.seq for r in self._queue if r.ids is not None and np.isin(r.ids, ids).any()), default=-1)
        self._apply_until(last)
        return self.trainer.cache_lookup(self._cache, ids)

    def cache(self) -> antagonist_cache.AntagonistCache:
        """The cache with every refresh applied (waits for all scoring in flight)."""
        self._apply_until(self._seq)
        return self._cache

    # -- applying, strictly in order --------------------------------------------------

    def _ready(self, r: _Refresh) -> bool:
        return r.handle is None or self.pool.ready(r.handle)

    def _apply_ready(self) -> None:
        while self._queue and self._ready(self._queue[0]):
            self._apply(self._queue.popleft())

    def _apply_until(self, seq: int) -> None:
        waited = False
        t0 = time.perf_counter()
        while self._queue and self._queue[0].seq <= seq:
            r = self._queue.popleft()
            waited |= not self._ready(r)
            self._apply(r)
        if waited:
            self.waits += 1
            self.wait_s += time.perf_counter() - t0
        self._apply_ready()

    def _apply(self, r: _Refresh) -> None:
        cache = self.trainer._prune(self._cache, jnp.asarray(r.keep))
        if r.handle is not None:
            rets = self.pool.result(r.handle, r.key, r.levels)
            cache = self.trainer.cache_update(cache, r.ids, rets)
        self._cache = cache
