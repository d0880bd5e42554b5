"""The scorer pool: antagonist returns trained off the critical path, folded in in order.

V_φ(antagonist) of a level does not depend on η, so it can be trained the moment the
level is handed out, by `Scorer` actors, while the learners run the next meta-steps;
a lifetime lasts many meta-steps, so the score is normally there long before it is
needed. The core decides everything about a refresh at once, on the buffer actor
(`Curriculum.plan`: prune to the ids still stored or in flight, book the runs each
handed-out level is owed, which depends on the runs booked before, never on a return);
the scorers only train the job it gives, and `ScoreBook` folds the returns in
(`Curriculum.fold`) strictly in the order the jobs were planned, so that a level's
running mean adds its runs in the core's order. Each job is folded as soon as its
returns are in, or when someone needs them: a lookup waits only for the jobs up to the
last one that holds one of the asked ids, and only if their returns are not ready yet;
a snapshot folds everything. A fold changes only its own ids' means and counts, so
timing changes when the cache learns a return, never what it holds when it is read: a
run with scorers equals the single-process run and resumes exactly.

Each job goes to one scorer, with the core's own batching and keys
(`Curriculum.antagonist_returns`), so the numbers are the core's, bit for bit. A scorer
that dies is replaced and its job run again (same key, same levels, same numbers).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import os
import time
from typing import Any

import jax
import numpy as np
import ray

from groove_core.curriculum.curriculum import Curriculum
from groove_core.metatrain import MetaTrainConfig, trainer_for
from groove_core.records import AntagonistJob, AntagonistRefresh
from services.runtime.cluster import actor_env
from services.runtime.errors import RuntimeFailure
from services.training import placement

# Scorers run at this niceness: their work has many meta-steps of slack (a level's
# score is needed only when its lifetime ends), while the learners, the buffer and the
# coordinator are on every step's critical path. Where they share cores, the kernel then
# gives the critical path the CPU first; a scorer that falls behind still gets all of it
# the moment a lookup has to wait for it (everything else is then idle). The increment
# is on top of Ray's own worker niceness (15 on this Ray); the kernel caps it at 19.
SCORER_NICENESS = 10


# A directory in this variable (of the Ray workers' environment) makes every scorer keep
# each job it ran there: the key, levels and seeds it got and the returns it gave. The
# cache holds only ids, means and counts, and a run's key depends on the refresh it was in
# (its step's key and its place in that job), so this is what lets a run's antagonist
# cache be recomputed with its own keys afterwards (tests/integration/test_chaos.py).
JOURNAL_ENV = "GROOVE_SCORER_JOURNAL"


class Scorer:
    """Trains antagonists: one job = the handed-out levels of one refresh."""

    def __init__(self, cfg: MetaTrainConfig, niceness: int = 0):
        if niceness:
            os.nice(niceness)
        self.curriculum = trainer_for(cfg).curriculum
        self.journal = os.environ.get(JOURNAL_ENV) or None

    def __repr__(self) -> str:
        return "Scorer"

    def ready(self) -> bool:
        return True

    def pid(self) -> int:
        return os.getpid()

    def score(self, key, levels, seeds) -> np.ndarray:
        """Returns of ``seeds[i]`` antagonist runs on each of ``levels`` ([n, ...]) →
        float32 [Σ seeds]."""
        returns = self.curriculum.antagonist_returns(key, levels, np.asarray(seeds))
        if self.journal is not None:
            write_job(self.journal, key, levels, seeds, returns)
        return returns


def write_job(directory, key, levels, seeds, returns) -> None:
    """One job as ``<hash of its inputs>.npz``: a job run again (its scorer died) lands on
    the same file. Written whole or not at all (a scorer killed mid-write leaves a tmp)."""
    arrays = {"key": np.asarray(key), "seeds": np.asarray(seeds), "returns": np.asarray(returns)}
    arrays.update({f"level_{i}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(levels))})
    digest = hashlib.sha1()
    for name in sorted(arrays):
        if name != "returns":
            digest.update(name.encode() + np.ascontiguousarray(arrays[name]).tobytes())
    path = os.path.join(directory, digest.hexdigest() + ".npz")
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def start_scorer(cfg: MetaTrainConfig, cpus: float):
    """A `Scorer` actor with ``cpus`` CPUs, at `SCORER_NICENESS`, spread over the nodes."""
    cls = ray.remote(num_cpus=cpus, max_restarts=0, scheduling_strategy=placement.SPREAD,
                     runtime_env={"env_vars": actor_env()})(Scorer)
    return cls.remote(cfg, SCORER_NICENESS)


def start_scorers(cfg: MetaTrainConfig, n: int, cpus: float, bound_s: float, tries: int = 3) -> list:
    """``n`` ready scorers. One whose node is lost while it starts (its actor dies before it
    answers) is started again, sized from what is free then: a helper's start must not end a
    run. One Ray cannot create within ``bound_s`` is refused in one line, not waited for."""
    started = [start_scorer(cfg, cpus) for _ in range(n)]
    for _ in range(tries):
        lost = []
        for i, a in enumerate(started):
            try:
                _ready(a, bound_s)
            except ray.exceptions.RayActorError:
                lost.append(i)
            except ray.exceptions.GetTimeoutError:
                raise RuntimeFailure(f"scorer {i} was not created in {bound_s:.0f} s: it asks CPU {cpus:g}; free: "
                                     f"{placement.free_text()}") from None
        if not lost:
            return started
        for i in lost:
            started[i] = start_scorer(cfg, placement.replacement_share(1, cpus))
    raise RuntimeFailure(f"{len(lost)} scorer(s) died while starting, {tries} times over: their nodes keep failing")


def _ready(actor, bound_s: float) -> None:
    """``actor.ready()``, waited for as long as it takes once Ray has placed the actor (a
    worker that starts slowly under load is not a placement problem); GetTimeoutError when
    it is still not placed after ``bound_s``."""
    ref, waited = actor.ready.remote(), 0.0
    while True:
        try:
            ray.get(ref, timeout=min(5.0, bound_s))
            return
        except ray.exceptions.GetTimeoutError:
            waited += min(5.0, bound_s)
            state = placement.actor_state(actor)
            if waited >= bound_s and state is not None and state.get("state") == "PENDING_CREATION":
                raise


class LocalPool:
    """Scores in this process, at once (tests, and a buffer without Ray scorers)."""

    def __init__(self, cfg: MetaTrainConfig):
        self._scorer = Scorer(cfg)

    def submit(self, job):
        return self._scorer.score(*job)

    def ready(self, handle) -> bool:
        return True

    def result(self, handle, job) -> np.ndarray:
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

    def submit(self, job):
        i = self._next % len(self.scorers)
        self._next += 1
        return i, self.scorers[i].score.remote(*job)

    def ready(self, handle) -> bool:
        done, _ = ray.wait([handle[1]], timeout=0)
        return bool(done)

    def result(self, handle, job) -> np.ndarray:
        i, ref = handle
        while True:
            try:
                return ray.get(ref)
            except ray.exceptions.RayActorError:
                try:
                    ray.kill(self.scorers[i])
                except Exception:  # already gone
                    pass
                # Sized from what is free now: its node may be gone with its CPUs.
                self.scorers[i] = start_scorer(self.cfg, placement.replacement_share(1, self.cpus))
                self.replaced += 1
                ref = self.scorers[i].score.remote(*job)


@dataclasses.dataclass
class _Pending:
    seq: int
    job: AntagonistJob  # kept to fold its returns in, and to rerun it if its scorer dies
    handle: Any


class ScoreBook:
    """The antagonist cache of a run, with the jobs of its refreshes folded in in order
    (see the module docstring). ``pool`` is a `LocalPool` or a `RayPool`."""

    def __init__(self, curriculum: Curriculum, pool, cache=None):
        self.curriculum = curriculum
        self.pool = pool
        self._queue: collections.deque[_Pending] = collections.deque()
        self._seq = 0
        self.waits = 0  # lookups that had to wait for a score (timing, not results)
        self.wait_s = 0.0  # seconds those lookups spent waiting
        self.reset(cache)

    def reset(self, cache) -> None:
        """Start from ``cache`` (a restored state); jobs in flight are dropped."""
        self._cache = cache
        self._queue.clear()

    @property
    def in_flight(self) -> int:
        return len(self._queue)

    def refresh(self, refresh: AntagonistRefresh) -> None:
        """The core's `Curriculum.plan` of ``refresh`` applied to the cache now, and its
        job submitted; its returns are folded in later, in order. Returns at once."""
        self._cache, job = self.curriculum.plan(self._cache, refresh)
        if job is not None:
            self._queue.append(_Pending(self._seq, job, self.pool.submit(job[:3])))
            self._seq += 1
        self._apply_ready()

    def lookup(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """``(mean [n], count [n])`` of ``ids`` as the core's cache would give them now,
        waiting only for the jobs that bring them."""
        ids = np.asarray(ids)
        last = max((p.seq for p in self._queue if np.isin(p.job.run_ids, ids).any()), default=-1)
        self._apply_until(last)
        return self.curriculum.cache_lookup(self._cache, ids)

    def current(self):
        """The cache with the jobs folded in so far (enough for the ids a `lookup` just
        asked for: a later job never touches another id's entry)."""
        return self._cache

    def cache(self):
        """The cache with every job folded in (waits for all scoring in flight)."""
        self._apply_until(self._seq)
        return self._cache

    # -- folding in, strictly in order ------------------------------------------------

    def _apply_ready(self) -> None:
        while self._queue and self.pool.ready(self._queue[0].handle):
            self._apply(self._queue.popleft())

    def _apply_until(self, seq: int) -> None:
        waited = False
        t0 = time.perf_counter()
        while self._queue and self._queue[0].seq <= seq:
            p = self._queue.popleft()
            waited |= not self.pool.ready(p.handle)
            self._apply(p)
        if waited:
            self.waits += 1
            self.wait_s += time.perf_counter() - t0
        self._apply_ready()

    def _apply(self, p: _Pending) -> None:
        self._cache = self.curriculum.fold(self._cache, p.job, self.pool.result(p.handle, p.job[:3]))
