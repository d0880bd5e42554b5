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
* GPU learners' replacements need a free GPU; those that none has room for are *held*
  (on a CPU, not stepped), so the run goes on with the learners that have a GPU.
* Replacements crowd the nodes that are left. When a node joins that holds none of the
  run's learners (a lost server whose Ray node a supervisor started again, or a new one),
  `Workers.rejoin` moves held learners and replacements onto it, as many as its free
  resources hold at the run's own share, between steps: rows and all (nothing is lost or
  restarted), so the run is back to its spread.
Fault-path keys are the current key folded with a count of faults: not part of the
uninterrupted run's key stream.

`Workers` holds all of it: the learner actors, the buffer actor, the calls in flight on
them, the restarts waiting for the learners, and the `FaultLog`. Every call on an actor
goes through it, so a death is noted and recovered in one place, and the engine only
composes the phases.
"""

from __future__ import annotations

import time

import jax
import numpy as np
import ray

from services.training import placement, summaries
from services.training.fault_log import FaultLog


MOVE_TIMEOUT_S = 120.0  # how long a rejoin waits for a learner to start on the node that came back


class _Unplaced(Exception):
    """A learner Ray did not create within the run's bound (`Workers.pending_bound_s`)."""


def lost_errors() -> tuple:
    """What a call on an actor that is gone raises: the actor's death (or, its node lost,
    its connection), or its result lost with that node's object store."""
    return ray.exceptions.RayActorError, ray.exceptions.ObjectLostError


def kill(actor) -> None:

    try:
        ray.kill(actor)
    except Exception:  # already gone
        pass


class Workers:
    """N learner actors of ``per_learner`` rows each and one buffer actor, with what their
    recovery needs: the last checkpoint's buffer and cache (``saved``, in the object store),
    the id counter, the buffer's stats and the current step key (``key``: the engine sets it
    as its step commits). ``new_learner(i, cpus, node)`` and ``new_buffer(cpus)`` start actors
    (``cpus`` None: the run's own share; ``node`` None: wherever placement puts it, else that
    node's id). ``needs``: what one learner asks of a node (its CPUs, and GPUs when it has
    them), for `rejoin`. ``new_reducer(node)`` starts a `actors.NodeReducer` on a node
    (None: every learner's gradient goes to the coordinator)."""

    def __init__(self, new_learner, new_buffer, num_learners: int, per_learner: int, cpu_share: float,
                 needs: dict | None = None, new_reducer=None, pending_bound_s: float | None = None, say=None):
        self._new_learner, self._new_buffer, self._new_reducer = new_learner, new_buffer, new_reducer
        self.per_learner, self.cpu_share = per_learner, cpu_share
        self.needs = needs or {"CPU": cpu_share}
        self.displaced: set[int] = set()  # learners started as replacements: on whatever node had room
        # Learners whose replacement no node had a device for: their rows on a holder (a
        # learner on a CPU, no GPU asked), not stepped, until a node with room joins.
        self.on_hold: set[int] = set()
        self._nodes_seen: frozenset = frozenset()  # the alive nodes at the last `rejoin` look
        self.log = FaultLog()
        self._node_of: dict[int, tuple] = {}  # learner index -> (its actor, its node id or the ref of the answer)
        self.waiting: tuple[str, object] | None = None  # the call the driver blocks on now: (what, its actor)
        # A learner Ray has not created within this bound is given up (its rows go to a holder).
        self.pending_bound_s = pending_bound_s
        self.unplaced: set[int] = set()  # learners given up so: their next actor is a holder
        self.say = say or (lambda line: print(line, flush=True))
        self.asked: dict[str, dict] = {}  # "learner i" -> the resources its current actor asked for
        self.learners = [self._learner(i, None, None) for i in range(num_learners)]
        self.asked.update({f"learner {i}": dict(self.needs) for i in range(num_learners)})
        self.buffer = new_buffer(None)
        ray.get(self.buffer.ready.remote())
        self._replace_until_ready(range(num_learners))
        self.pending: list[tuple[int, object]] = []  # (learner index, or -1: the buffer; ref)
        self.restarts = None  # ObjectRef of the last curriculum phase's Restarts, or None
        self.key = None
        self.next_id = 0
        self.buffer_stats: dict = {}
        self.saved, self.saved_step = None, -1
        self._reducers: dict[str, object] = {}  # node -> its NodeReducer

    @property
    def num_rows(self) -> int:
        return len(self.learners) * self.per_learner

    def rows_of(self, i: int) -> np.ndarray:
        return np.arange(i * self.per_learner, (i + 1) * self.per_learner, dtype=np.int32)

    # -- state ----------------------------------------------------------------------------

    def start(self, lifetimes, buffer, cache, next_id: int, step: int, key) -> None:
        """Hand every learner its rows of ``lifetimes`` (host arrays) and the buffer its state.

        An actor lost while the run starts (before its first step) loses nothing: its rows
        and the buffer's state are all here, so a learner is replaced and handed the same
        rows, and the buffer is started again with the same state."""
        self.restarts, self.next_id, self.key = None, next_id, key
        rows = lambda i: jax.tree.map(lambda a: a[self.rows_of(i)], lifetimes)  # noqa: E731
        self._replace_until_ready(range(len(self.learners)), lambda i: self.learners[i].set_lifetimes.remote(rows(i)))
        while True:
            try:
                ray.get(self.buffer.set_state.remote(buffer, cache))
                break
            except lost_errors():
                kill(self.buffer)
                self.buffer = self._new_buffer(placement.replacement_share(1, self.cpu_share))
                self.log.buffer_restores += 1
        self.save(jax.device_get((buffer, cache)), step)
        self.buffer_stats = self.call_buffer("stats")

    def _replace_until_ready(self, learners, call=None) -> None:
        """``call(i)`` (default: ``ready``) on each learner of ``learners``; a learner lost
        before it answers is replaced (`_new_actors`: held where no device has room) and
        called again, until all have answered."""
        call = call or (lambda i: self.learners[i].ready.remote())
        todo = list(learners)
        while todo:
            self.answers_of(todo, [call(i) for i in todo])
            todo = sorted(self.log.dead)
            self._new_actors(todo)

    def save(self, buffer_and_cache, step: int) -> None:
        """What a dead buffer is restored from: the last checkpoint's buffer and cache."""
        self.saved, self.saved_step = ray.put(buffer_and_cache), step

    def close(self) -> None:
        for a in (*self.learners, self.buffer, *self._reducers.values()):
            kill(a)

    # -- calls ----------------------------------------------------------------------------

    def step_learners(self, eta_ref, key) -> list[tuple]:
        """Every learner's meta-step on its rows, the waiting restarts applied first:
        ``[(summary ref, Ended ref)]`` in learner order, not waited for; ``(None, None)`` for
        a held learner (it is not stepped)."""
        step = lambda lr: lr.step.options(num_returns=2).remote(eta_ref, key, self.restarts)  # noqa: E731
        calls = [(None, None) if i in self.on_hold else step(lr) for i, lr in enumerate(self.learners)]
        self.restarts = None
        return calls

    def gather(self, refs: list, per_node: bool) -> tuple[dict, list]:
        """The learners' answers (``refs``) as ``({learner index: summary without gradient},
        [(gradient, rows), ...])``. With ``per_node``, the learners sharing a node other than
        the driver's add their gradients there first (`actors.NodeReducer`): one gradient per
        such node. A lost learner is noted dead; a lost reduction asks its learners instead.
        A held learner's ref is None: it has no answer."""
        groups = self._node_groups() if per_node and self._new_reducer is not None else []
        grouped = {i for _, members in groups for i in members}
        direct = [i for i in range(len(refs)) if i not in grouped and refs[i] is not None]
        for node, _ in groups:
            if node not in self._reducers:
                self._reducers[node] = self._new_reducer(node)
        tasks = [(node, members, self._reducers[node].reduce.remote([refs[i] for i in members]))
                 for node, members in groups]
        got, parts = {}, []
        for node, members, task in tasks:
            try:
                answered, part = ray.get(task)
            except ray.exceptions.RayError:  # its node lost, most likely: a new one next time
                kill(self._reducers.pop(node))
                direct += members
                continue
            for i, s in zip(members, answered):
                if s is None:
                    self.log.dead.add(i)
                else:
                    got[i] = s
            if part is not None:
                parts.append(part)
        for i, s in self.answers_of(direct, [refs[i] for i in direct]).items():
            got[i], part = summaries.split(s)
            parts.append(part)
        return got, parts

    def _learner(self, i: int, cpus, node, device: bool = True):
        """A new learner actor for index ``i`` (a holder when not ``device``), its node asked at
        once: actor calls run in order, so the answer comes before its first meta-step's and
        no look-up (`learner_nodes`) ever waits behind a step."""
        actor = self._new_learner(i, cpus, node, device)
        self._node_of[i] = (actor, actor.node.remote())
        return actor

    def learner_nodes(self) -> dict[int, str]:
        """``{learner index: its node id}`` of the current learners, each asked once per actor
        (`_learner`); a learner lost before it answered is left out and noted dead."""
        out = {}
        for i, lr in enumerate(self.learners):
            actor, node = self._node_of.get(i, (None, None))
            if actor is not lr:  # a move that failed left the old actor in place
                actor, node = lr, lr.node.remote()
            if isinstance(node, ray.ObjectRef):
                try:
                    node = ray.get(node)
                except lost_errors():
                    self.log.dead.add(i)
                    continue
                self._node_of[i] = (actor, node)
            out[i] = node
        return out

    def _node_groups(self) -> list[tuple[str, list[int]]]:
        """``[(node, learner indices)]`` of the nodes other than the driver's that hold more
        than one learner."""
        here = placement.driver_node()
        by_node: dict[str, list[int]] = {}
        for i, node in self.learner_nodes().items():
            if node != here and i not in self.on_hold:
                by_node.setdefault(node, []).append(i)
        return [(node, members) for node, members in sorted(by_node.items()) if len(members) > 1]

    def answers(self, refs: list) -> dict:
        """``{learner index: its answer}`` for the learners that answered; the others are noted dead."""
        return self.answers_of(range(len(refs)), refs)

    def answers_of(self, learners, refs: list) -> dict:
        """`answers` for calls on the learners of the indices ``learners``, in order."""
        got = {}
        for i, ref in zip(learners, refs):
            self.waiting = (f"learner {i}", self.learners[i])
            try:
                got[i] = self._get_learner(i, ref)
            except lost_errors():
                self.log.dead.add(i)
            except _Unplaced:
                self._give_up(i)
        self.waiting = None
        return got

    def _get_learner(self, i: int, ref):
        """``ray.get`` of a call on learner ``i``; `_Unplaced` when the actor is still not
        created after ``pending_bound_s`` (a call on a created actor is waited for as long as
        it takes: a slow step is not a placement problem)."""
        if self.pending_bound_s is None or i in self.unplaced:
            # a holder asks only a CPU share: it is waited for (a slow worker start under load
            # must not be given up again and again; the stall watch says what it waits for)
            return ray.get(ref)
        t0 = time.monotonic()
        while True:
            ready, _ = ray.wait([ref], timeout=min(5.0, self.pending_bound_s))
            if ready:
                return ray.get(ref)
            if time.monotonic() - t0 >= self.pending_bound_s:
                state = placement.actor_state(self.learners[i])
                if state is not None and state.get("state") in ("PENDING_CREATION", "DEPENDENCIES_UNREADY"):
                    raise _Unplaced(i)

    def _give_up(self, i: int) -> None:
        """Learner ``i`` was never created: say so in one line; it is replaced as a holder."""
        asks = placement.spell(self.asked.get(f"learner {i}", {}))
        self.say(f"groove train: learner {i} was not created in {self.pending_bound_s:.0f} s: it asks {asks}; "
                 f"free: {placement.free_text()}; its rows go to a holder until a node has room")
        kill(self.learners[i])
        self.unplaced.add(i)
        self.log.dead.add(i)

    def dead_rows(self) -> tuple[list[int], np.ndarray]:
        """The learners noted dead, and the global rows they held (lost rows)."""
        dead = sorted(self.log.dead)
        rows = [self.rows_of(i) for i in dead]
        return dead, np.concatenate(rows) if rows else np.zeros(0, np.int32)

    def flush_restarts(self) -> None:
        """Apply the restarts waiting for the next meta-step now (a snapshot reads rows)."""
        if self.restarts is not None:
            self.pending += [(i, lr.restart.remote(self.restarts)) for i, lr in enumerate(self.learners)]
            self.restarts = None

    def wait(self) -> None:
        """Wait for the calls in flight; note learners that died, recreate a dead buffer."""
        pending, self.pending = self.pending, []
        buffer_died = False
        for who, ref in pending:
            self.waiting = ("the buffer", self.buffer) if who < 0 else (f"learner {who}", self.learners[who])
            try:
                ray.get(ref) if who < 0 else self._get_learner(who, ref)
            except lost_errors():
                if who < 0:
                    buffer_died = True
                else:
                    self.log.dead.add(who)
            except _Unplaced:
                self._give_up(who)
        self.waiting = None
        if buffer_died:
            self.restore_buffer()

    def call_buffer(self, method: str, *args):
        """A call on the buffer actor; if it has died, recreate it and call again."""
        while True:
            self.waiting = (f"the buffer's {method}", self.buffer)
            try:
                return ray.get(getattr(self.buffer, method).remote(*args))
            except lost_errors():
                self.restore_buffer()
            finally:
                self.waiting = None

    def curriculum(self, key, antagonist_key, ended_refs, dead, lost_rows) -> dict:
        """The buffer's one call of a step: the curriculum phase on the `Ended` objects
        (by reference: they go from the learners to the buffer) and ``lost_rows``, the rows
        of the learners in ``dead``; its `Restarts` stay in the object store for the
        learners' next call, and those learners are replaced with their rows fresh from
        them. Returns the buffer's report. A buffer that died is restored and the call made
        again (a learner found dead then is left for the next recovery: its rows were not
        handed new levels)."""
        while True:
            restarts, report = self.buffer.curriculum_step.options(num_returns=2).remote(
                key, antagonist_key, lost_rows, *ended_refs
            )
            self.waiting = ("the buffer's curriculum step (its scorers' antagonist returns)", self.buffer)
            try:
                report = ray.get(report)
                break
            except lost_errors():
                self.restore_buffer()
            finally:
                self.waiting = None
        self.restarts = restarts
        self.next_id = max(self.next_id, report["next_id"])
        self.replace(dead, restarts)
        return report

    # -- recovery -------------------------------------------------------------------------

    def replace(self, dead, restarts) -> None:
        """New actors for the learners in ``dead`` (`_new_actors`), all their rows fresh from
        ``restarts`` (a ref of the `Restarts` that handed their rows new levels); a held
        learner's too, on its CPU (a lost server's eight wait there for a server to return)."""
        self._new_actors(dead)
        for i in dead:
            self.pending.append((i, self.learners[i].start_fresh.remote(restarts)))

    def _new_actors(self, dead) -> None:
        """New actors for the learners in ``dead``, at the CPU share free now; as holders
        (`on_hold`, no GPU asked) those that no free device has room for. The start uses it
        too, so a GPU learner lost while the run starts does not wait for a GPU either."""
        if not dead:
            return
        for i in dead:
            kill(self.learners[i])  # first, so that what they held may be free when counted
        cpus = placement.replacement_share(len(dead), self.cpu_share)
        room = placement.device_room({**self.needs, "CPU": cpus})  # the whole request, at the share it asks
        placed = 0
        for i in dead:
            # one that Ray could not create before goes to a holder, room or not: rejoin moves it
            device = i not in self.unplaced and (room is None or placed < room)
            placed += device
            if not device and i not in self.unplaced:
                self.say(f"groove train: learner {i} is replaced by a holder: no live node has room for "
                         f"{placement.spell({**self.needs, 'CPU': cpus})} (free: {placement.free_text()}); it moves back when "
                         "one has")
            self.learners[i] = self._learner(i, cpus, None, device)
            self.asked[f"learner {i}"] = {**self.needs, "CPU": cpus} if device else {"CPU": cpus}
            self.log.learners_replaced += 1
            self.log.dead.discard(i)
            self.on_hold.discard(i)
            (self.displaced if device else self.on_hold).add(i)

    def recover_learners(self) -> None:
        """Between steps: the dead learners' rows through the curriculum phase, as lost rows,
        and onto new actors."""
        dead, lost = self.dead_rows()
        k = jax.random.fold_in(self.key, 0x5EED0000 + self.log.learners_replaced)
        k_curriculum, k_antagonist = (np.asarray(x) for x in jax.random.split(k))
        self.curriculum(k_curriculum, k_antagonist, [], dead, lost)
        self.log.lost_between += int(lost.size)

    def rejoin(self) -> int:
        """Between steps: move held learners onto any node with room for them (nodes with
        none of the run's learners first), and replacements onto nodes that hold none of the
        run's learners, as many as each node's free resources hold at the run's share, with
        their rows as they are. Looks at every step while a learner is held (a device may
        have come free anywhere), else only while there are replacements and the set of
        alive nodes has changed since the last look: one GCS query a step, then. Returns how
        many moved; a learner found dead meanwhile is left to the next step's recovery."""
        if not self.displaced and not self.on_hold:
            return 0
        free = placement.free_by_node()
        if frozenset(free) == self._nodes_seen and not self.on_hold:
            return 0
        self._nodes_seen = frozenset(free)
        occupied = {node for i, node in self.learner_nodes().items() if i not in self.on_hold}
        plan: dict[int, str] = {}  # learner -> the node it moves to
        for node in sorted(free, key=lambda n: (n in occupied, n)):
            room = placement.room(free[node], self.needs)
            todo = sorted(self.on_hold - self.log.dead)
            if node not in occupied:
                todo += sorted(self.displaced - self.log.dead)
            plan.update((i, node) for i in [i for i in todo if i not in plan][:room])
        if not plan:
            return 0
        self.flush_restarts()
        self.wait()
        return sum(self._move(i, node) for i, node in plan.items() if i not in self.log.dead)

    def wait_for_a_learner(self, poll_s: float = 2.0) -> float:
        """While every learner is held (every GPU server lost), wait, looking for room at each
        poll, rather than let the run count meta-steps that no learner takes: the run goes on
        with fewer learners, never with none (a holder found dead ends the wait: the step's
        recovery replaces it). Returns the seconds waited."""
        t0 = time.monotonic()
        while self.learners and len(self.on_hold) == len(self.learners) and not self.log.dead:
            time.sleep(poll_s)
            self.rejoin()
        return time.monotonic() - t0

    def _move(self, i: int, node: str) -> int:
        """Learner ``i`` onto ``node``: its rows read, a new actor there given them, the old
        one ended. 0 (and nothing changed) when either is lost on the way."""
        try:
            life = ray.get(self.learners[i].lifetimes.remote())
        except lost_errors():
            self.log.dead.add(i)
            return 0
        new = self._learner(i, None, node)
        try:
            # Bounded: the node was seen with room, but it may go again, or fill, meanwhile.
            ray.get(new.set_lifetimes.remote(life), timeout=MOVE_TIMEOUT_S)
        except Exception:  # lost, unschedulable or timed out: the learner stays where it is
            kill(new)
            return 0
        kill(self.learners[i])
        self.learners[i] = new
        self.displaced.discard(i)
        self.on_hold.discard(i)
        self.unplaced.discard(i)
        self.log.learners_rejoined += 1
        return 1

    def gather_lifetimes(self) -> list:
        """Every learner's rows (restarts applied), replacing learners found dead first."""
        while True:
            self.flush_restarts()
            self.wait()
            if self.log.dead:
                self.recover_learners()
                continue
            parts = self.answers([lr.lifetimes.remote() for lr in self.learners])
            if not self.log.dead:
                return [parts[i] for i in sorted(parts)]

    def restore_buffer(self) -> None:
        """Recreate the buffer actor from the last checkpoint's buffer and cache, with the
        in-flight record of the rows the learners hold now; again if the new one dies too."""
        while True:
            try:
                return self._restore_buffer()
            except lost_errors():  # the new actor went too (e.g. placed on a node not yet declared dead)
                pass

    def _restore_buffer(self) -> None:
        kill(self.buffer)
        self.buffer = self._new_buffer(placement.replacement_share(1, self.cpu_share))
        self.pending = [(who, ref) for who, ref in self.pending if who >= 0]  # the dead actor's calls
        self.log.buffer_restores += 1
        self.log.scorers_replaced_before += self.buffer_stats.pop("scorer/replaced", 0)  # once, if retried
        self.log.buffer_restored_from = self.saved_step
        self.flush_restarts()
        self.wait()
        size = self.num_rows
        live_ids = np.full(size, -1, np.int32)
        levels = None
        live = self.answers([lr.live.remote() for lr in self.learners])  # a dead one's rows restart as lost rows
        for i, (ids, lv) in sorted(live.items()):
            rows = self.rows_of(i)
            live_ids[rows] = ids
            if levels is None:
                levels = jax.tree.map(lambda a: np.repeat(np.asarray(a)[:1], size, 0), lv)
            for leaf, part in zip(jax.tree.leaves(levels), jax.tree.leaves(lv)):
                leaf[rows] = part
        k = np.asarray(jax.random.fold_in(self.key, 0x0B0F0000 + self.log.buffer_restores))
        ray.get(self.buffer.restore.remote(self.saved, live_ids, levels, self.next_id, k))
        self.buffer_stats = ray.get(self.buffer.stats.remote())

    # -- what the driver waits for ---------------------------------------------------------

    def describe_wait(self) -> str:
        """What the driver is blocked on now, in words (`services.training.stall`): the call,
        its actor's node, and for an actor Ray has not created what it asks for against what
        each live node has free."""
        if self.waiting is None:
            return "no actor call (the coordinator's own work)"
        what, actor = self.waiting
        return placement.describe_call(what, actor, self.asked.get(what, {}))

    # -- counts ---------------------------------------------------------------------------

    def counts(self) -> dict:
        return self.log.counts(self.buffer_stats)

    def metrics(self, lost_rows: int, answered: int) -> dict:
        return {**self.log.metrics(lost_rows, answered, self.buffer_stats), "fault/learners_held": len(self.on_hold)}
