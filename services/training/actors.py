"""Ray actors of meta-training: thin holders of state that call `groove_core`'s phases.

`LearnerWorker` holds the lifetimes of global rows ``offset … offset+B−1`` (agents,
levels, ages) and runs the core's learner phase on them. Per meta-step it gets η
(once, through the object store), the step key, and the `Restarts` record of the last
step's curriculum phase (straight from the buffer actor's object); it applies the
restarts of its rows, runs the phase, and returns a small summary (summed meta-gradient,
count, per-row metrics) to the coordinator and its `Ended` record, as a separate object,
for the buffer actor.

`LevelBufferWorker` holds the one global PLR buffer (with the in-flight record) and the
antagonist cache; one call per step runs the curriculum phase on the learners' `Ended`
records and starts the scorers on the handed-out levels (`services.training.scorers`).

Both are plain classes (testable in-process); `learner_actor` and `level_buffer_actor`
wrap them as Ray actors with the right resources. All randomness arrives as keys, and
every per-row draw is keyed by the global row, so results never depend on which actor
ran first or how the rows are split.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np
import ray
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from groove_core import lifetimes as lt
from groove_core import records
from groove_core import step_metrics
from groove_core.metatrain import MetaTrainConfig, trainer_for
from groove_core.phases import merge_ended
from services.runtime.cluster import actor_env
from services.runtime.devices import device_names
from services.training import faults, placement, summaries
from services.training import scorers as sc


class LearnerWorker:
    """One learner: rows ``offset … offset+size−1`` of a run of ``cfg.num_lifetimes``."""

    def __init__(self, cfg: MetaTrainConfig, offset: int, size: int, shard: bool = True):
        self.cfg, self.offset, self.size = cfg, offset, size
        self.phase = trainer_for(cfg).learner
        # A learner that sees several devices (an actor given several GPUs, or CPU devices
        # forced by XLA_FLAGS) splits its rows over all of them: the lifetime axis
        # sharded, η replicated; XLA turns the sum over lifetimes into a cross-device
        # reduction. The rows must divide evenly.
        devices = jax.devices()
        self.mesh = None
        if shard and len(devices) > 1 and size % len(devices) == 0:
            self.mesh = Mesh(np.array(devices), ("lifetimes",))
            self._row_sharding = NamedSharding(self.mesh, PartitionSpec("lifetimes"))
            self._replicated = NamedSharding(self.mesh, PartitionSpec())
        self.life: lt.Lifetimes | None = None
        self._faults: list[str] = []

    def __repr__(self) -> str:
        # Ray names the actor by this in its logs, the dashboard and `ray list actors`.
        return f"LearnerWorker(rows {self.offset}-{self.offset + self.size - 1})"

    def ready(self) -> bool:
        return True

    def pid(self) -> int:
        return os.getpid()

    def node(self) -> str:
        """The id of the Ray node this learner runs on."""
        return ray.get_runtime_context().get_node_id()

    def devices(self) -> list[str]:
        return device_names()

    def inject_fault(self, kind: str) -> None:
        """Fault drills (and tests): ``"nan_gradient"`` makes the next meta-gradient NaN,
        as a numerical blow-up would; the coordinator must skip it and count it."""
        if kind != "nan_gradient":
            raise ValueError(f"unknown fault {kind!r}")
        self._faults.append(kind)

    def accelerators(self) -> dict:
        """The GPUs Ray assigned this learner and what it made visible to JAX."""
        return {"gpu_ids": [str(g) for g in ray.get_gpu_ids()], "cuda_visible": os.environ.get("CUDA_VISIBLE_DEVICES")}

    def _put_rows(self, tree):
        """[B, ...] arrays onto the device(s): split over the lifetime axis when sharded."""
        return jax.device_put(tree, self._row_sharding) if self.mesh is not None else jax.device_put(tree)

    # -- state ----------------------------------------------------------------------------

    def set_lifetimes(self, life: lt.Lifetimes) -> None:
        self.life = self._put_rows(life)

    def start_fresh(self, restarts: records.Restarts) -> None:
        """Every row fresh (a replacement for a learner that died): ``restarts`` holds an
        entry for each of this learner's rows."""
        rows, valid = np.asarray(restarts.rows), np.asarray(restarts.valid)
        mine = valid & (rows >= self.offset) & (rows < self.offset + self.size)
        order = np.nonzero(mine)[0][np.argsort(rows[mine])]
        if order.size != self.size:
            raise ValueError(f"a fresh start needs all {self.size} rows, got {order.size}")
        levels = jax.tree.map(lambda a: np.asarray(a)[order], restarts.levels)
        ph = self.phase
        # A placeholder batch on the right levels; the restart then draws every agent
        # from the restart key, as for any other restarted row.
        life = lt.init(restarts.key, levels, np.asarray(restarts.level_ids)[order], ph.env, ph.agent, ph.rule,
                       ph.meta_cfg, stagger=False)
        self.life = self._put_rows(ph.restart(life, restarts, self.offset))

    def lifetimes(self) -> lt.Lifetimes:
        return jax.device_get(self.life)

    def live(self):
        """``(level_ids [B], levels [B, ...])`` this learner's rows hold now."""
        return jax.device_get((self.life.level_ids, self.life.levels))

    def restart(self, restarts: records.Restarts | None) -> None:
        self.life = self.phase.restart(self.life, restarts, self.offset)

    # -- the learner phase ----------------------------------------------------------------

    def step(self, eta, key, restarts: records.Restarts | None = None):
        """Apply last step's ``restarts`` to this learner's rows, then the core's learner
        phase. Returns ``(summary, ended)``: summary = summed gradient, count, per-row
        metrics [B], the number of rows that ended, and the seconds of jitted work (for
        the coordinator-overhead figure); ``ended`` (an `Ended`, or None) goes on to the
        buffer actor without passing through the coordinator."""
        t0 = time.perf_counter()
        self.restart(restarts)
        if self.mesh is not None:
            eta = jax.device_put(eta, self._replicated)
        grad, count, metrics, ended, self.life = self.phase.step(eta, self.life, key, self.offset)
        jax.block_until_ready((grad, self.life))
        seconds = time.perf_counter() - t0
        if self._faults:
            self._faults.pop(0)
            grad = jax.tree.map(lambda g: g * np.nan, grad)
        summary = {
            "grad": jax.device_get(grad),
            "count": count,
            "metrics": jax.device_get(metrics),
            "ended": 0 if ended is None else ended.num,
            "seconds": seconds,
        }
        return summary, None if ended is None else jax.device_get(ended)


class LevelBufferWorker:
    """The global PLR buffer and antagonist cache of a run of ``cfg.num_lifetimes``.

    The cache is a `ScoreBook`: antagonists of handed-out levels are trained by the
    ``scorers`` (Ray `Scorer` actors; none: in this process, at once) and their returns
    folded in in order; a lookup waits only for a score that is not in yet.
    """

    def __init__(self, cfg: MetaTrainConfig, scorers: list | None = None, scorer_cpus: float = 1.0):
        self.trainer = trainer_for(cfg)
        self.curriculum = self.trainer.curriculum
        pool = sc.RayPool(cfg, scorers, scorer_cpus) if scorers else sc.LocalPool(cfg)
        self.book = sc.ScoreBook(self.curriculum, pool)
        self.buffer = None
        # The antagonist refresh of the last hand-out, not yet handed to the book: it runs
        # in a follow-up call this actor makes to itself, after the reply that the
        # coordinator waits for, so planning it (prune, booking the runs) and submitting
        # the scorer job stay off the step's critical path. Every method applies it
        # first, so nothing ever reads the cache without it.
        self._deferred: records.AntagonistRefresh | None = None

    def ready(self) -> bool:
        return True

    def pid(self) -> int:
        return os.getpid()

    def set_state(self, buffer, cache) -> None:
        self._deferred = None  # refreshes in flight are dropped with the old state
        self.buffer = jax.device_put(buffer)
        self.book.reset(jax.device_put(cache))

    def get_state(self):
        self.flush()
        return jax.device_get((self.buffer, self.book.cache()))

    def flush(self) -> None:
        """Hand the deferred antagonist refresh to the book (idempotent)."""
        if self._deferred is not None:
            deferred, self._deferred = self._deferred, None
            self.book.refresh(deferred)

    def _flush_later(self) -> None:
        try:
            ray.get_runtime_context().current_actor.flush.remote()  # queued behind this call
        except Exception:  # not an actor (in-process use): now
            self.flush()

    def restore(self, saved, live_ids, live_levels, next_id: int, key) -> None:
        """Start again from a checkpoint's ``saved = (buffer, cache)``, with the in-flight
        record the learners hold now (``live_ids`` [L] and their levels), ids handed out
        since never reused (``next_id``), and the antagonists of live levels the cache
        lacks trained again (``key``)."""
        buffer, cache = saved
        buffer = buffer.replace(live_ids=np.asarray(live_ids, np.int32),
                                next_id=np.int32(max(int(buffer.next_id), next_id)))
        self.set_state(buffer, cache)
        # (No levels: every learner died too; their rows restart as lost rows and are scored then.)
        if live_levels is not None:
            again = self.curriculum.score_live(self.buffer, self.book.cache(), live_ids, live_levels, key)
            if again is not None:
                self.book.refresh(again)

    def curriculum_step(self, key, antagonist_key, lost_rows, *parts):
        """One call for the curriculum half of a step (the core's `Curriculum.step`) on
        the learners' `Ended` records (``parts``) and the ``lost_rows`` of learners that
        died; the antagonist refresh it asks for is handed to the scorers just after this
        call returns. Returns ``(restarts, report)``: the `Restarts` for the learners (None
        when no row restarts), and the ended rows' ``metrics``, the buffer's and the
        scorers' ``stats``, the count of ``evaluated`` rows and the ``next_id`` of a fresh
        level."""
        self.flush()
        ended = merge_ended(parts, lost_rows, jax.tree.map(lambda a: a[0], self.buffer.levels))
        if ended is not None:
            self.book.lookup(np.asarray(ended.level_ids)[np.asarray(ended.report)])  # waits for scores not in yet
        half = self.curriculum.step(self.buffer, self.book.current(), ended, key, antagonist_key)
        self.buffer, self._deferred = half.buffer, half.refresh
        report = {"metrics": half.metrics, "evaluated": half.evaluated, "stats": self.stats(),
                  "next_id": int(self.buffer.next_id)}
        if self._deferred is not None:
            self._flush_later()
        return half.restarts, report

    def stats(self) -> dict:
        out = step_metrics.buffer(self.buffer)  # the buffer itself is never deferred
        out["scorer/waits"] = self.book.waits
        out["scorer/wait_s"] = self.book.wait_s
        out["scorer/in_flight"] = self.book.in_flight
        out["scorer/replaced"] = getattr(self.book.pool, "replaced", 0)
        return out


class NodeReducer:
    """One per server, beside its learners, adding their gradients (`faults.Workers.gather`).
    An actor, not a task: as a zero-CPU task the reduction made a 16-learner step 4.4 s
    instead of 1.1 s (`benchmarks/netns_links.py`), as if each task started a worker."""

    def reduce(self, refs: list) -> tuple[list, tuple | None]:
        """`summaries.reduce` of the learners' answers ``refs`` (in a list, so Ray hands them
        over unresolved): each fetched here from the node's shared memory, a learner lost
        meanwhile answered as None."""
        got = []
        for ref in refs:
            try:
                got.append(ray.get(ref))
            except faults.lost_errors():
                got.append(None)
        return summaries.reduce(got)


def learner_actor(use_gpu: bool, cpus: float):
    """`LearnerWorker` as a Ray actor with ``cpus`` CPUs (fractional, so more learners than
    cores can share a small machine) and, on GPU clusters, one GPU each. The CPU share is
    the same either way: it is what lets the buffer and scorers fit beside the learners.
    Spread over the nodes, never pinned (`services.training.placement`), except where a
    rejoin moves a replacement onto a node that came back (`faults.Workers.rejoin`)."""
    opts = {"num_gpus": 1, "num_cpus": cpus} if use_gpu else {"num_cpus": cpus}
    return ray.remote(**opts, max_restarts=0, scheduling_strategy=placement.SPREAD,
                      runtime_env={"env_vars": actor_env()})(LearnerWorker)


def holder_options() -> dict:
    """`learner_actor`'s options for a *holder*: a learner that asks no GPU and runs JAX on
    its CPU, to keep the rows of a learner whose replacement no GPU had room for, unstepped,
    until a node with room joins (`faults.Workers`)."""
    return {"num_gpus": 0, "runtime_env": {"env_vars": {**actor_env(), "JAX_PLATFORMS": "cpu"}}}


def level_buffer_actor(cpus: float):
    """`LevelBufferWorker` as a Ray actor, on Ray's default placement (the driver's node
    while it has room: `services.training.placement`)."""
    return ray.remote(num_cpus=cpus, max_restarts=0, runtime_env={"env_vars": actor_env()})(LevelBufferWorker)


def node_reducer(node: str):
    """A `NodeReducer` on ``node`` (hard: it reads that node's shared memory, or nothing)."""
    return ray.remote(num_cpus=0, max_restarts=0, runtime_env={"env_vars": actor_env()})(NodeReducer).options(
        scheduling_strategy=placement.on_node(node)).remote()
