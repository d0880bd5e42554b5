"""`faults.Workers` on its own: real Ray actors on the session's local cluster, with
stand-in learner and buffer actors (the calls' shapes, none of the science), killed with
`ray.kill`. The whole-run fault tests are in tests/integration/test_faults.py."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from services.training import actors, faults
from services.training.fault_log import FaultLog

PER_LEARNER = 2


class StandInLearner:
    """Holds the level ids of its rows; a `Restarts` is ``{"ids", "valid"}`` over all rows."""

    def __init__(self, offset: int, size: int):
        self.rows = np.arange(offset, offset + size)
        self.ids = self.rows.copy()
        self.fresh = False

    def ready(self):
        return True

    def pid(self):
        return os.getpid()

    def set_lifetimes(self, life):
        self.ids = np.asarray(life["ids"])

    def restart(self, restarts):
        if restarts is not None:
            mine = np.asarray(restarts["valid"])[self.rows]
            self.ids = np.where(mine, np.asarray(restarts["ids"])[self.rows], self.ids)

    def start_fresh(self, restarts):
        self.restart(restarts)
        self.fresh = True

    def step(self, eta, key, restarts=None):
        self.restart(restarts)
        return {"grad": float(eta), "count": len(self.rows), "ended": True}, {"rows": self.rows}

    def lifetimes(self):
        return {"ids": self.ids, "fresh": self.fresh}

    def node(self):
        import ray

        self.node_asks = getattr(self, "node_asks", 0) + 1
        return ray.get_runtime_context().get_node_id()

    def asked(self):
        return getattr(self, "node_asks", 0)

    def live(self):
        return self.ids, {"x": self.ids.astype(np.float32)}


class StandInBuffer:
    def __init__(self, num_rows: int):
        self.num_rows, self.next_id, self.calls = num_rows, 100, []

    def ready(self):
        return True

    def set_state(self, buffer, cache):
        self.calls.append(("set_state", buffer, cache))

    def get_state(self):
        return "buffer", "cache"

    def stats(self):
        return {"scorer/replaced": 0, "calls": len(self.calls)}

    def curriculum_step(self, key, antagonist_key, lost_rows, *ended):
        # New levels for the lost rows only (the stand-in's ended rows keep theirs).
        ids = np.arange(self.next_id, self.next_id + self.num_rows)
        self.next_id += self.num_rows
        self.calls.append(("curriculum_step", [int(r) for r in lost_rows], len(ended)))
        restarts = {"ids": ids, "valid": np.isin(np.arange(self.num_rows), lost_rows)}
        return restarts, {"next_id": self.next_id, "stats": self.stats(), "evaluated": len(ended), "metrics": {}}

    def restore(self, saved, live_ids, levels, next_id, key):
        self.calls.append(("restore", saved, np.asarray(live_ids).tolist(), int(next_id)))
        self.next_id = max(self.next_id, int(next_id))

    def recorded(self):
        return self.calls


def kill(actor) -> None:
    """`ray.kill`, and wait until the actor is gone (the kill is asynchronous)."""
    import ray

    ray.kill(actor, no_restart=True)
    with pytest.raises(ray.exceptions.RayActorError):
        for _ in range(100):
            ray.get(actor.ready.remote())


@pytest.fixture(scope="module")
def workers(ray_cluster):
    """One set of actors for the module (starting them is most of its time): each test
    kills some and reads what the recovery did, relative to where it found them."""
    import jax

    ray = ray_cluster
    learner_cls, buffer_cls = ray.remote(num_cpus=0)(StandInLearner), ray.remote(num_cpus=0)(StandInBuffer)
    placed = []  # (learner index, node asked for) of every learner started

    def new_learner(i, cpus, node, device=True):
        placed.append((i, node))
        return learner_cls.remote(i * PER_LEARNER, PER_LEARNER)

    w = faults.Workers(new_learner, lambda cpus: buffer_cls.remote(2 * PER_LEARNER), 2, PER_LEARNER, cpu_share=0.1,
                       new_reducer=actors.node_reducer)
    w.placed = placed
    w.start({"ids": np.arange(4)}, "buffer0", "cache0", next_id=4, step=7, key=jax.random.PRNGKey(0))
    yield w
    w.close()


def ids_of(workers) -> list[list[int]]:
    import ray

    workers.flush_restarts()
    workers.wait()
    return [ray.get(lr.live.remote())[0].tolist() for lr in workers.learners]


def test_a_learner_that_dies_is_noted_and_its_rows_replaced_fresh(workers):
    import ray

    replaced = workers.log.learners_replaced
    before = ids_of(workers)
    old = workers.learners[0]
    old_pid = ray.get(old.pid.remote())
    kill(old)
    calls = workers.step_learners(1.0, None)
    got = workers.answers([summary for summary, _ in calls])
    assert set(got) == {1} and workers.log.dead == {0}
    dead, lost = workers.dead_rows()
    assert dead == [0] and lost.tolist() == [0, 1]

    report = workers.curriculum(None, None, [calls[1][1]], dead, lost)
    assert report["evaluated"] == 1
    assert workers.log.dead == set() and workers.log.learners_replaced == replaced + 1
    workers.wait()  # the replacement's fresh start
    new = workers.learners[0]
    assert new is not old and ray.get(new.pid.remote()) != old_pid
    life = ray.get(new.lifetimes.remote())
    n = workers.next_id  # the buffer's new ids for the 4 rows end below it
    assert life["fresh"] and life["ids"].tolist() == [n - 4, n - 3]  # its rows from the step's restarts
    assert ids_of(workers)[1] == before[1]  # the survivor's rows keep their levels
    assert ray.get(workers.buffer.recorded.remote())[-1] == ("curriculum_step", [0, 1], 1)


def test_gather_lifetimes_recovers_a_dead_learner_first_and_counts_its_rows_once(workers):
    import ray

    replaced = workers.log.learners_replaced
    before = ids_of(workers)
    kill(workers.learners[1])
    parts = workers.gather_lifetimes()
    n = workers.next_id
    assert [p["ids"].tolist() for p in parts] == [before[0], [n - 2, n - 1]]  # learner 1 fresh, on new levels
    assert [p["fresh"] for p in parts][1]
    assert workers.log.learners_replaced == replaced + 1 and workers.log.lost_between == PER_LEARNER
    m = workers.metrics(lost_rows=0, answered=2)
    assert m["fault/lost_lifetimes"] == PER_LEARNER and m["fault/learners_replaced"] == replaced + 1
    assert workers.metrics(lost_rows=0, answered=2)["fault/lost_lifetimes"] == 0  # reported once
    assert ray.get(workers.buffer.recorded.remote())[-1] == ("curriculum_step", [2, 3], 0)


def test_a_dead_buffer_is_restored_from_the_saved_state_with_the_rows_in_flight(workers):
    import ray

    restores = workers.log.buffer_restores
    live = [i for ids in ids_of(workers) for i in ids]
    workers.save(("buffer1", "cache1"), step=9)
    kill(workers.buffer)
    assert workers.call_buffer("get_state") == ("buffer", "cache")  # answered by the restored actor
    assert workers.log.buffer_restores == restores + 1 and workers.log.buffer_restored_from == 9
    (restore,) = [c for c in ray.get(workers.buffer.recorded.remote()) if c[0] == "restore"]
    assert restore[1] == ("buffer1", "cache1") and restore[2] == live and restore[3] == workers.next_id
    assert workers.counts()["buffer_restores"] == restores + 1


def test_an_actor_lost_while_the_run_starts_is_replaced_and_loses_nothing(workers):
    """Start-up is recovered as a step is: a learner lost before its rows arrive gets the
    same rows on a replacement (they are all in the state being started from)."""
    import ray

    replaced, restores = workers.log.learners_replaced, workers.log.buffer_restores
    kill(workers.learners[1])
    kill(workers.buffer)
    workers.start({"ids": np.array([40, 41, 42, 43])}, "buffer2", "cache2", next_id=44, step=11,
                  key=workers.key)
    assert ids_of(workers) == [[40, 41], [42, 43]]
    assert workers.log.learners_replaced == replaced + 1 and workers.log.buffer_restores == restores + 1
    assert ("set_state", "buffer2", "cache2") in ray.get(workers.buffer.recorded.remote())
    assert workers.saved_step == 11


def test_counts_go_on_from_a_checkpoint():
    log = FaultLog()
    log.load({"learners_replaced": 3, "learners_rejoined": 2, "buffer_restores": 1, "scorers_replaced": 2})
    want = {"learners_replaced": 3, "learners_rejoined": 2, "buffer_restores": 1, "scorers_replaced": 3}
    assert log.counts({"scorer/replaced": 1}) == want
    assert log.counts({}) == {**want, "scorers_replaced": 2}


def test_replacements_move_onto_a_node_that_joins_with_their_rows(workers, monkeypatch):
    """`rejoin` is a no-op until the node set changes; then each node with none of the
    run's learners takes as many replacements as its free resources hold, rows unchanged.
    (One real node here: the joined node is a second name for the free resources; the
    placement itself is checked across real nodes in tests/integration/test_nodes.py.)"""
    import ray

    from services.training import placement

    kill(workers.learners[0])
    workers.gather_lifetimes()  # learner 0 replaced between steps
    assert 0 in workers.displaced
    here = ray.get(workers.learners[1].node.remote())
    monkeypatch.setattr(placement, "free_by_node", lambda: {here: {"CPU": 2.0}})
    assert workers.rejoin() == 0  # the first look: every node holds a learner
    before, rejoined = ids_of(workers), workers.log.learners_rejoined
    monkeypatch.setattr(placement, "free_by_node", lambda: {here: {"CPU": 2.0}, "joined": {"CPU": 0.15}})
    displaced = sorted(workers.displaced)
    assert workers.rejoin() == 1  # room for one at the run's 0.1 CPU
    assert workers.placed[-1] == (displaced[0], "joined")
    assert ids_of(workers) == before  # moved with its rows: nothing restarted
    assert workers.log.learners_rejoined == rejoined + 1 and displaced[0] not in workers.displaced
    assert workers.rejoin() == 0  # nothing changed since
    assert workers.metrics(lost_rows=0, answered=2)["fault/learners_rejoined"] == rejoined + 1


def test_learners_sharing_a_node_add_their_gradients_there_and_a_lost_one_is_noted(workers, monkeypatch):
    """`gather` with ``per_node``: the learners of a node other than the driver's send one
    gradient, their sum with their rows; one killed before it answers is noted dead and
    adds neither. (One real node here, so the driver's node is given another name.)"""
    import ray

    from services.training import placement

    workers.gather_lifetimes()  # whatever an earlier test left dead, replaced first
    flat, flat_parts = workers.gather([s for s, _ in workers.step_learners(ray.put(1.5), None)], per_node=False)
    assert sorted(flat) == [0, 1] and sorted(flat_parts) == [(1.5, 2), (1.5, 2)]
    monkeypatch.setattr(placement, "driver_node", lambda: "the driver's own node")
    got, parts = workers.gather([s for s, _ in workers.step_learners(ray.put(1.5), None)], per_node=True)
    assert sorted(got) == [0, 1] and all("grad" not in s for s in got.values())
    assert parts == [(3.0, 4)]  # one gradient for the node: 2 learners x 1.5, over their 4 rows
    kill(workers.learners[1])
    got, parts = workers.gather([s for s, _ in workers.step_learners(ray.put(1.5), None)], per_node=True)
    assert sorted(got) == [0] and parts == [(1.5, 2)] and workers.log.dead == {1}
    workers.gather_lifetimes()  # replaced, for the module's next test
    assert not workers.log.dead


def test_each_learner_is_asked_its_node_once_when_it_starts(workers):
    """`learner_nodes` (what the per-server reduction and `rejoin` read): the node of every
    current learner, asked when its actor started and never again, also for a replacement."""
    import ray

    workers.gather_lifetimes()
    here = ray.get_runtime_context().get_node_id()
    assert workers.learner_nodes() == {0: here, 1: here}
    workers.learner_nodes()
    kill(workers.learners[0])
    workers.gather_lifetimes()  # learner 0 replaced by a new actor
    assert workers.learner_nodes() == {0: here, 1: here}
    assert [ray.get(lr.asked.remote()) for lr in workers.learners] == [1, 1]


def test_a_replacement_no_gpu_has_room_for_is_held_unstepped_until_a_node_with_room_joins(ray_cluster, monkeypatch):
    """GPU learners (``needs`` has a GPU): a dead learner's replacement needs a free GPU. With
    none free (the session cluster has none) it starts as a holder, its rows fresh and not
    stepped: the step averages the others, `fault/learners_held` is 1. When a node with a
    free GPU joins, the held learner moves there with its rows and is stepped again."""
    import jax

    from services.training import placement

    ray = ray_cluster
    learner_cls, buffer_cls = ray.remote(num_cpus=0)(StandInLearner), ray.remote(num_cpus=0)(StandInBuffer)
    started = []  # (learner index, node asked for, with a device) of every learner started

    def new_learner(i, cpus, node, device=True):
        started.append((i, node, device))
        return learner_cls.remote(i * PER_LEARNER, PER_LEARNER)

    w = faults.Workers(new_learner, lambda cpus: buffer_cls.remote(2 * PER_LEARNER), 2, PER_LEARNER, cpu_share=0.1,
                       needs={"CPU": 0.1, "GPU": 1.0})
    try:
        w.start({"ids": np.arange(4)}, "buffer0", "cache0", next_id=4, step=0, key=jax.random.PRNGKey(0))
        kill(w.learners[1])
        calls = w.step_learners(ray.put(1.0), None)
        got, _ = w.gather([s for s, _ in calls], per_node=False)
        assert set(got) == {0} and w.log.dead == {1}
        w.curriculum(None, None, [calls[0][1]], *w.dead_rows())
        assert started[-1] == (1, None, False) and w.on_hold == {1} and not w.displaced
        w.wait()
        held_ids = ray.get(w.learners[1].live.remote())[0].tolist()
        assert ray.get(w.learners[1].lifetimes.remote())["fresh"] and held_ids == [w.next_id - 2, w.next_id - 1]
        calls = w.step_learners(ray.put(1.0), None)
        assert calls[1] == (None, None)  # not stepped
        got, parts = w.gather([s for s, _ in calls], per_node=False)
        assert set(got) == {0} and parts == [(1.0, PER_LEARNER)] and not w.log.dead
        assert w.metrics(lost_rows=0, answered=1)["fault/learners_held"] == 1
        w.curriculum(None, None, [calls[0][1]], *w.dead_rows())

        here = ray.get(w.learners[0].node.remote())
        monkeypatch.setattr(placement, "free_by_node", lambda: {here: {"CPU": 2.0}})
        assert w.rejoin() == 0 and w.on_hold == {1}  # no GPU anywhere yet
        monkeypatch.setattr(placement, "free_by_node", lambda: {here: {"CPU": 2.0}, "joined": {"CPU": 1.0, "GPU": 8.0}})
        assert w.rejoin() == 1 and started[-1] == (1, "joined", True) and not w.on_hold
        assert ray.get(w.learners[1].live.remote())[0].tolist() == held_ids  # moved with its rows
        got, parts = w.gather([s for s, _ in w.step_learners(ray.put(1.0), None)], per_node=False)
        assert set(got) == {0, 1} and w.metrics(lost_rows=0, answered=2)["fault/learners_held"] == 0

        # Every learner lost, no GPU anywhere: both held, and the run waits for room instead
        # of counting steps that no learner takes; a server with two free GPUs ends the wait.
        monkeypatch.setattr(placement, "free_by_node", lambda: {here: {"CPU": 2.0}})
        kill(w.learners[0])
        kill(w.learners[1])
        calls = w.step_learners(ray.put(1.0), None)
        assert w.gather([s for s, _ in calls], per_node=False) == ({}, [])
        w.curriculum(None, None, [], *w.dead_rows())
        assert w.on_hold == {0, 1}
        looks = []

        def free():
            looks.append(1)
            return {here: {"CPU": 2.0}, **({"back": {"CPU": 1.0, "GPU": 2.0}} if len(looks) > 3 else {})}

        monkeypatch.setattr(placement, "free_by_node", free)
        assert w.wait_for_a_learner(poll_s=0.01) > 0 and len(looks) > 3
        assert not w.on_hold and [n for _, n, _ in started[-2:]] == ["back", "back"]
    finally:
        w.close()


def test_a_gpu_learner_lost_while_the_run_starts_is_held_not_waited_for(ray_cluster):
    """The start's recovery is the step's: a GPU learner lost before it took its rows gets a
    holder when no GPU is free (the session cluster has none), handed the same rows, rather
    than a replacement that would wait for a GPU (and the run with it)."""
    import jax

    ray = ray_cluster
    learner_cls, buffer_cls = ray.remote(num_cpus=0)(StandInLearner), ray.remote(num_cpus=0)(StandInBuffer)
    started = []

    def new_learner(i, cpus, node, device=True):
        started.append((i, device))
        return learner_cls.remote(i * PER_LEARNER, PER_LEARNER)

    w = faults.Workers(new_learner, lambda cpus: buffer_cls.remote(2 * PER_LEARNER), 2, PER_LEARNER, cpu_share=0.1,
                       needs={"CPU": 0.1, "GPU": 1.0})
    try:
        kill(w.learners[1])
        w.start({"ids": np.arange(4)}, "buffer0", "cache0", next_id=4, step=0, key=jax.random.PRNGKey(0))
        assert started[-1] == (1, False) and w.on_hold == {1} and w.log.learners_replaced == 1
        assert ray.get(w.learners[1].lifetimes.remote())["ids"].tolist() == [2, 3]  # its own rows
        calls = w.step_learners(ray.put(1.0), None)
        assert calls[1] == (None, None)  # held: not stepped
        got, _ = w.gather([s for s, _ in calls], per_node=False)
        assert set(got) == {0} and not w.log.dead
    finally:
        w.close()


def test_room_is_the_whole_request_on_one_node():
    """A node with free GPUs but no free CPU holds no GPU learner, and a node with CPU but no
    GPU holds none either: room is counted on every resource a replacement asks, node by node."""
    from services.training import placement

    needs = {"CPU": 0.5, "GPU": 1.0}
    free = {"w1": {"CPU": 0.0, "GPU": 7.0}, "head": {"CPU": 2.0}}
    assert placement.device_room(needs, free) == 0
    assert placement.device_room(needs, {**free, "w2": {"CPU": 1.0, "GPU": 8.0}}) == 2  # its CPU holds two
    assert placement.device_room({**needs, "memory": 4e9}, {"w2": {"CPU": 1.0, "GPU": 8.0, "memory": 6e9}}) == 1
    assert placement.device_room({"CPU": 0.5}, free) is None  # CPU learners: shares shrink to fit instead


def test_a_replacement_whose_cpu_fits_nowhere_is_held_not_waited_for(ray_cluster, monkeypatch):
    """The cluster of the documented recipe after a GPU server's loss: the other server has
    free GPUs but no CPU (its learner and a scorer hold it), the head CPU but no GPU. The
    replacement starts as a holder at once, rather than as an actor that would sit pending."""
    import jax

    from services.training import placement

    ray = ray_cluster
    learner_cls, buffer_cls = ray.remote(num_cpus=0)(StandInLearner), ray.remote(num_cpus=0)(StandInBuffer)
    started = []

    def new_learner(i, cpus, node, device=True):
        started.append((i, device))
        return learner_cls.remote(i * PER_LEARNER, PER_LEARNER)

    said = []
    w = faults.Workers(new_learner, lambda cpus: buffer_cls.remote(2 * PER_LEARNER), 2, PER_LEARNER, cpu_share=0.5,
                       needs={"CPU": 0.5, "GPU": 1.0}, say=said.append)
    try:
        w.start({"ids": np.arange(4)}, "buffer0", "cache0", next_id=4, step=0, key=jax.random.PRNGKey(0))
        monkeypatch.setattr(placement, "free_by_node", lambda: {"w1": {"CPU": 0.0, "GPU": 7.0}, "head": {"CPU": 1.0}})
        monkeypatch.setattr(placement, "node_cpus", lambda free=False: [0.0, 1.0])
        kill(w.learners[1])
        calls = w.step_learners(ray.put(1.0), None)
        w.gather([s for s, _ in calls], per_node=False)
        w.curriculum(None, None, [calls[0][1]], *w.dead_rows())
        assert started[-1] == (1, False) and w.on_hold == {1}
        (line,) = said  # the run says so, once, with what it asked and what was free
        assert "learner 1 is replaced by a holder" in line and "GPU" in line and "w1" in line
    finally:
        w.close()


def test_a_wait_on_an_actor_ray_cannot_create_is_described_with_what_it_asks(workers, ray_cluster):
    """What a stalled step's line says (`services.training.stall`): the call blocked on, and
    for an actor still pending creation, what it asks for against what the nodes have free."""
    ray = ray_cluster
    w = workers
    pending = ray.remote(num_cpus=0.5, num_gpus=1)(StandInBuffer).remote(1)  # the session cluster has no GPU
    w.waiting = ("learner 1", pending)
    w.asked["learner 1"] = {"CPU": 0.5, "GPU": 1.0}
    from services.training import placement

    for _ in range(50):  # the GCS registers a new actor a moment after the call returns
        if placement.actor_state(pending) is not None:
            break
        time.sleep(0.2)
    text = w.describe_wait()
    assert text.startswith("learner 1, not created yet: it asks {CPU 0.5, GPU 1}; free: ") and "CPU" in text
    w.waiting = ("the buffer's stats", w.buffer)
    assert w.describe_wait().startswith("the buffer's stats on node ")
    w.waiting = None
    assert "coordinator" in w.describe_wait()
    kill(pending)


def test_a_learner_ray_cannot_create_goes_to_a_holder_after_the_bound_and_says_so(ray_cluster):
    """A learner whose actor Ray leaves pending (it asks a GPU that no node has, as a memory or
    custom resource no node has free would be) is given up after ``pending_bound_s``: one line
    says which learner, what it asks and what the nodes have free, and its rows go to a holder."""
    import jax

    ray = ray_cluster
    learner_cls, buffer_cls = ray.remote(num_cpus=0)(StandInLearner), ray.remote(num_cpus=0)(StandInBuffer)
    said, started = [], []

    def new_learner(i, cpus, node, device=True):
        started.append((i, device))
        cls = learner_cls.options(num_gpus=1) if device and i == 1 else learner_cls  # the session cluster has no GPU
        return cls.remote(i * PER_LEARNER, PER_LEARNER)

    w = faults.Workers(new_learner, lambda cpus: buffer_cls.remote(2 * PER_LEARNER), 2, PER_LEARNER, cpu_share=0.1,
                       pending_bound_s=3.0, say=said.append)
    try:
        w.start({"ids": np.arange(4)}, "buffer0", "cache0", next_id=4, step=0, key=jax.random.PRNGKey(0))
        assert started == [(0, True), (1, True), (1, False)] and w.on_hold == {1} and w.unplaced == {1}
        assert len(said) == 1 and said[0].startswith("groove train: learner 1 was not created in 3 s: it asks {CPU 0.1}")
        assert "its rows go to a holder" in said[0] and "free: " in said[0]
        assert ray.get(w.learners[1].lifetimes.remote())["ids"].tolist() == [2, 3]  # its own rows, on the holder
    finally:
        w.close()
