"""Fault recovery of the Ray engine: a learner or the buffer actor that dies.

* A learner found dead (a call on it fails with `RayActorError`) is replaced by a new
  actor. The step in which that is found adds the survivors' gradients only. The dead
  learner's rows are *lost*: none of them is evaluated or reported (not even one that was
  due to end); they go through the curriculum phase as unevaluated rows and all restart
  on the replacement as fresh lifetimes (age 0, θ ~ p(θ)) on newly handed-out levels,
  exactly as ended rows restart. From then on the run is a valid run, but no longer the
  one an uninterrupted run would have given.
* The buffer actor found dead is recreated from the buffer and antagonist cache of the
  last checkpoint: the coordinator takes a snapshot only to checkpoint it, and the engine
  keeps that snapshot's buffer and cache in the object store (owned by the driver, so
  it outlives any other node; not read back from disk). Then the in-flight record the
  learners hold now, the id counter moved past every id handed out, and the antagonists
  of live levels missing from that cache trained again. What happened to the buffer
  since that checkpoint is lost.
* A node that goes takes all of these at once. A call on an actor of a lost node fails
  as soon as its connection does (`ActorUnavailableError`), before Ray declares the node
  dead; replacements are sized from the CPUs free on the nodes left
  (`services.training.placement`), and one that Ray placed on the lost node before it
  was declared dead dies with it and is replaced again.
Fault-path keys are the current key folded with a count of faults: not part of the
uninterrupted run's key stream.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from services.training import placement


@dataclasses.dataclass
class FaultLog:
    dead: set = dataclasses.field(default_factory=set)  # learners found dead, not yet replaced
    learners_replaced: int = 0
    buffer_restores: int = 0
    buffer_restored_from: int = -1  # the checkpoint step of the last restore (-1: none)
    lost_between: int = 0  # rows lost between steps (found by a snapshot), not yet reported
    # Scorers are started by the buffer actor, which owns them: a buffer that dies takes
    # the ones it started with it, and its successor counts from 0. This keeps the
    # replacements the lost buffers had made, so the run's count only grows.
    scorers_replaced_before: int = 0

    def counts(self, buffer_stats: dict) -> dict:
        """The run's fault counts so far, as a checkpoint keeps them for a resumed run."""
        return {"learners_replaced": self.learners_replaced, "buffer_restores": self.buffer_restores,
                "scorers_replaced": self.scorers_replaced_before + buffer_stats.get("scorer/replaced", 0)}

    def load(self, counts: dict) -> None:
        """Go on from a checkpoint's `counts` (none in a checkpoint of a fresh or older run)."""
        self.learners_replaced = int(counts.get("learners_replaced", 0))
        self.buffer_restores = int(counts.get("buffer_restores", 0))
        self.scorers_replaced_before = int(counts.get("scorers_replaced", 0))

    def metrics(self, lost_rows: int, answered: int, buffer_stats: dict) -> dict:
        lost_rows, self.lost_between = lost_rows + self.lost_between, 0
        counts = self.counts(buffer_stats)
        out = {
            "scorer/replaced": counts["scorers_replaced"],
            "fault/learners_replaced": self.learners_replaced,
            "fault/buffer_restores": self.buffer_restores,
            "fault/lost_lifetimes": lost_rows,  # this step's, and those lost since the last
            "fault/learners_answered": answered,  # learners whose gradient this step averaged
        }
        if self.buffer_restored_from >= 0:
            out["fault/buffer_restored_from"] = self.buffer_restored_from
        return out


def lost_errors() -> tuple:
    """What a call on an actor that is gone raises: the actor's death (or, its node lost,
    its connection), or its result lost with that node's object store."""
    import ray

    return ray.exceptions.RayActorError, ray.exceptions.ObjectLostError


def kill(actor) -> None:
    import ray

    try:
        ray.kill(actor)
    except Exception:  # already gone
        pass


def answers(engine, refs: list) -> dict:
    """``{learner index: its answer}`` for the learners that answered; the others are noted dead."""
    import ray

    got = {}
    for i, ref in enumerate(refs):
        try:
            got[i] = ray.get(ref)
        except lost_errors():
            engine.faults.dead.add(i)
    return got


def dead_rows(engine) -> tuple[list[int], np.ndarray]:
    """The learners noted dead, and the global rows they held (lost rows)."""
    dead = sorted(engine.faults.dead)
    rows = [engine.rows_of(i) for i in dead]
    return dead, np.concatenate(rows) if rows else np.zeros(0, np.int32)


def wait(engine) -> None:
    """Wait for the calls in flight; note learners that died, recreate a dead buffer."""
    import ray

    pending, engine.pending = engine.pending, []
    buffer_died = False
    for who, ref in pending:
        try:
            ray.get(ref)
        except lost_errors():
            if who < 0:
                buffer_died = True
            else:
                engine.faults.dead.add(who)
    if buffer_died:
        restore_buffer(engine)


def call_buffer(engine, method: str, *args):
    """A call on the buffer actor; if it has died, recreate it and call again."""
    import ray

    while True:
        try:
            return ray.get(getattr(engine.buffer, method).remote(*args))
        except lost_errors():
            restore_buffer(engine)


def curriculum_call(engine, key, antagonist_key, lost_rows, ended_refs):
    """The buffer's one call of a step: ``(Restarts ref, report)``. The `Ended` objects
    go from the learners to the buffer by reference; the `Restarts` stay in the object
    store for the learners. A buffer that died is restored and the call made again."""
    import ray

    while True:
        restarts, report = engine.buffer.curriculum_step.options(num_returns=2).remote(
            key, antagonist_key, lost_rows, *ended_refs
        )
        try:
            return restarts, ray.get(report)
        except lost_errors():
            restore_buffer(engine)


def replace_learners(engine, dead, restarts) -> None:
    """New actors for the learners in ``dead``, all their rows fresh from ``restarts``
    (a ref of the `Restarts` that handed their rows new levels), sized from the CPUs
    free now."""

    cpus = placement.replacement_share(len(dead), engine.cpu_share)
    for i in dead:
        kill(engine.learners[i])
        engine.learners[i] = engine.new_learner(i, cpus)
        engine.pending.append((i, engine.learners[i].start_fresh.remote(restarts)))
        engine.faults.learners_replaced += 1
        engine.faults.dead.discard(i)


def recover_learners(engine) -> None:
    """Between steps: the dead learners' rows through the curriculum phase, as lost rows,
    and onto new actors."""
    dead, lost = dead_rows(engine)
    k = jax.random.fold_in(engine.held.key, 0x5EED0000 + engine.faults.learners_replaced)
    k_curriculum, k_antagonist = (np.asarray(x) for x in jax.random.split(k))
    restarts, report = curriculum_call(engine, k_curriculum, k_antagonist, lost, [])
    engine.next_id = max(engine.next_id, report["next_id"])
    replace_learners(engine, dead, restarts)
    engine.faults.lost_between += int(lost.size)


def gather_lifetimes(engine) -> list:
    """Every learner's rows (restarts applied), replacing learners found dead first."""
    while True:
        engine.flush_restarts()
        wait(engine)
        if engine.faults.dead:
            recover_learners(engine)
            continue
        parts = answers(engine, [lr.lifetimes.remote() for lr in engine.learners])
        if not engine.faults.dead:
            return [parts[i] for i in sorted(parts)]


def restore_buffer(engine) -> None:
    """Recreate the buffer actor from the last checkpoint's buffer and cache, with the
    in-flight record of the rows the learners hold now; again if the new one dies too."""
    while True:
        try:
            return _restore_buffer(engine)
        except lost_errors():  # the new actor went too (e.g. placed on a node not yet declared dead)
            pass


def _restore_buffer(engine) -> None:
    import ray

    kill(engine.buffer)
    engine.buffer = engine.new_buffer(placement.replacement_share(1, engine.cpu_share))
    engine.pending = [(who, ref) for who, ref in engine.pending if who >= 0]  # the dead actor's calls
    engine.faults.buffer_restores += 1
    engine.faults.scorers_replaced_before += engine.buffer_stats.pop("scorer/replaced", 0)  # once, if retried
    engine.faults.buffer_restored_from = engine.saved_step
    engine.flush_restarts()
    wait(engine)
    size = engine.trainer.cfg.num_lifetimes
    live_ids = np.full(size, -1, np.int32)
    levels = None
    live = answers(engine, [lr.live.remote() for lr in engine.learners])  # a dead one's rows restart as lost rows
    for i, (ids, lv) in sorted(live.items()):
        rows = engine.rows_of(i)
        live_ids[rows] = ids
        if levels is None:
            levels = jax.tree.map(lambda a: np.repeat(np.asarray(a)[:1], size, 0), lv)
        for leaf, part in zip(jax.tree.leaves(levels), jax.tree.leaves(lv)):
            leaf[rows] = part
    k = np.asarray(jax.random.fold_in(engine.held.key, 0x0B0F0000 + engine.faults.buffer_restores))
    ray.get(engine.buffer.restore.remote(engine.saved, live_ids, levels, engine.next_id, k))
    engine.buffer_stats = ray.get(engine.buffer.stats.remote())
