"""Faults, by killing real processes: a learner actor, the buffer actor, a scorer actor,
and `groove train` itself (SIGKILL), plus a non-finite meta-gradient.

The actor tests share one `RayEngine` (2 learners x 2 lifetimes, smoke preset) on the
session's Ray cluster and kill its processes with SIGKILL between steps; each test
checks what the next steps did against what docs/cluster.md promises.
"""

from __future__ import annotations

import os
import re
import signal

import jax
import numpy as np
import pytest

from groove_core.curriculum import antagonist_cache
from groove_core.metatrain import trainer_for
from services.config import job as config
from services.checkpoints import Checkpointer

from cli_checks import signal_console_train
from loud_skip import skip_loudly
from store_template import fresh_store


@pytest.fixture(scope="module")
def job():
    return config.resolve("smoke", overrides=["lifetimes_per_learner=2"], flags={"num_learners": 2})


@pytest.fixture(scope="module")
def engine(job, ray_cluster):
    from services.training.ray_engine import RayEngine

    eng = RayEngine(job)
    eng.start(trainer_for(job.global_core()).init())
    eng.step()  # compiled everywhere before anything is killed
    yield eng
    eng.close()


def sigkill(actor) -> int:
    import ray

    pid = ray.get(actor.pid.remote())
    os.kill(pid, signal.SIGKILL)
    return pid


def rows(tree, sl):
    return jax.tree.map(lambda a: np.asarray(a)[sl], tree)


def test_killed_learner_is_replaced_and_its_step_averages_the_survivors(engine, job):
    import ray

    from services.training.actors import LearnerWorker

    before = engine.snapshot()
    t = engine.trainer
    # What the fault step must apply: learner 1's gradient alone (rows 2..3, count 2).
    _, k_learn, *_ = t.step_keys(before.key)
    life = before.lifetimes
    ending = np.asarray(life.age + job.meta.num_inner_updates >= life.length)
    worker = LearnerWorker(job.global_core(), 2, 2)
    worker.set_lifetimes(rows(life, slice(2, 4)))
    survivor, _ = worker.step(jax.device_get(before.eta), np.asarray(k_learn))
    want_eta = engine._apply(before.eta, before.opt_state, survivor["grad"], 2)[0]

    old = engine.workers.learners[0]
    pid = sigkill(old)
    m = engine.step()

    assert m["fault/learners_replaced"] == 1 and m["fault/lost_lifetimes"] == 2
    assert m["meta/skipped"] == 0
    assert engine.workers.learners[0] is not old and ray.get(engine.workers.learners[0].pid.remote()) != pid
    for got, want in zip(jax.tree.leaves(engine.eta), jax.tree.leaves(want_eta)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-7)
    # Survivors' own lifetimes ended as usual; the lost ones were not evaluated or counted.
    assert int(engine.held.lifetimes_ended) == int(before.lifetimes_ended) + int(ending[2:4].sum())

    after = engine.snapshot()
    lt = after.lifetimes
    assert np.array_equal(np.asarray(lt.age)[:2], [0, 0])  # fresh lifetimes on the replacement
    new_ids = np.asarray(lt.level_ids)[:2]
    stored = set(np.asarray(after.buffer.ids)[np.asarray(after.buffer.filled)].tolist())
    fresh = new_ids >= int(before.buffer.next_id)
    assert all(f or i in stored for f, i in zip(fresh, new_ids))  # new levels: fresh or replayed
    fresh_agents = rows(lt.agents, slice(0, 2))
    assert not np.array_equal(jax.tree.leaves(fresh_agents)[0], jax.tree.leaves(rows(life.agents, slice(0, 2)))[0])
    for _ in range(3):  # and the run goes on
        m = engine.step()
    assert m["fault/learners_replaced"] == 1 and m["fault/lost_lifetimes"] == 0


def live_ids(engine) -> set:
    """The level ids the learners' rows hold (the last step's restarts applied)."""
    import ray

    engine.workers.flush_restarts()
    engine.workers.wait()
    return {int(i) for lr in engine.workers.learners for i in ray.get(lr.live.remote())[0]}


def test_killed_buffer_is_restored_from_the_last_checkpoint(engine):
    saved = engine.snapshot()  # what the coordinator's checkpoint holds
    live_then = set(np.asarray(saved.lifetimes.level_ids).tolist())
    # Run on until levels were handed out after it: the restored cache lacks their antagonists.
    for _ in range(20):
        engine.step()
        if live_ids(engine) - live_then:
            break
    assert live_ids(engine) - live_then
    restores = engine.workers.log.buffer_restores
    sigkill(engine.workers.buffer)
    ended = int(engine.held.lifetimes_ended)
    for _ in range(8):  # lifetimes end and are scored against the restored cache
        m = engine.step()
    assert engine.workers.log.buffer_restores == restores + 1 and m["fault/buffer_restores"] == restores + 1
    assert int(engine.held.lifetimes_ended) > ended

    state = engine.snapshot()
    ids = np.asarray(state.lifetimes.level_ids)
    # No id names two different levels (two lifetimes may replay the same stored one).
    live = rows(state.lifetimes.levels, slice(None))
    for i in set(ids.tolist()):
        same = np.nonzero(ids == i)[0]
        for leaf in jax.tree.leaves(live):
            assert all(np.array_equal(leaf[same[0]], leaf[j]) for j in same)
    stored = np.asarray(state.buffer.ids)[np.asarray(state.buffer.filled)]
    assert len(set(stored.tolist())) == len(stored)
    # The restored buffer's in-flight record is the learners' rows, not the checkpoint's.
    assert np.array_equal(np.asarray(state.buffer.live_ids), ids)
    assert int(state.buffer.next_id) > ids.max()
    assert (np.asarray(antagonist_cache.lookup(state.cache, ids)[1]) > 0).all()  # every live level scored


def test_scorers_run_below_the_critical_path(engine):
    """Scorers run niced below the learners and the buffer (`start_scorer`, which also
    makes a dead one's replacement)."""
    import os

    import ray

    from services.training.scorers import SCORER_NICENESS

    def niceness(actor):
        return os.getpriority(os.PRIO_PROCESS, ray.get(actor.pid.remote()))

    # Ray starts its workers niced already (15 here); the kernel caps niceness at 19, so under
    # a niced pytest (`nice -n 5 pytest`) the learners are at 19 and nothing can sit below them.
    (base,) = {niceness(a) for a in (engine.workers.buffer, *engine.workers.learners)}
    skip_loudly("the scorers' niceness check", f"the learners already run at niceness {base}, the kernel's "
                "limit; run pytest un-niced" if base >= 19 else None)
    assert {niceness(s) for s in engine.scorers} == {min(base + SCORER_NICENESS, 19)}


def test_killed_scorer_is_replaced_and_its_jobs_rerun(engine):
    sigkill(engine.scorers[0])
    next_id = engine.workers.next_id
    for _ in range(40):  # until a fresh level (a scoring job) was handed out
        engine.step()
        if engine.workers.next_id > next_id:
            break
    assert engine.workers.next_id > next_id
    state = engine.snapshot()  # every refresh applied: the dead scorer's jobs ran again
    assert engine.workers.call_buffer("stats")["scorer/replaced"] >= 1
    ids = np.asarray(state.lifetimes.level_ids)
    assert (np.asarray(antagonist_cache.lookup(state.cache, ids)[1]) > 0).all()
    # A buffer that dies takes the scorer it started in place of the dead one with it (it
    # owns it); its successor, handed the run's first scorers, replaces the dead one again.
    # The run's count keeps what the lost buffer had counted, so it only grows.
    replaced = engine.step()["scorer/replaced"]
    assert replaced >= 1
    sigkill(engine.workers.buffer)
    counts = [engine.step()["scorer/replaced"] for _ in range(3)]
    engine.snapshot()  # every refresh applied: the successor's jobs ran
    counts.append(engine.step()["scorer/replaced"])
    assert min(counts) >= replaced and counts[-1] >= replaced + 1, counts


def test_learner_found_dead_at_a_snapshot_restarts_fresh(engine):
    replaced = engine.workers.log.learners_replaced
    sigkill(engine.workers.learners[1])
    state = engine.snapshot()  # the checkpoint path finds it dead, replaces it, then reads
    assert engine.workers.log.learners_replaced == replaced + 1
    assert np.array_equal(np.asarray(state.lifetimes.age)[2:4], [0, 0])
    assert (np.asarray(antagonist_cache.lookup(state.cache, state.lifetimes.level_ids)[1]) > 0).all()
    m = engine.step()  # reports the rows lost between steps, once
    assert m["fault/lost_lifetimes"] == 2 and m["fault/learners_answered"] == 2
    assert engine.step()["fault/lost_lifetimes"] == 0


def test_non_finite_meta_gradient_is_skipped_and_counted(engine):
    import ray

    eta, opt, skipped = engine.eta, engine.held.opt_state, engine.skipped_total
    ray.get(engine.workers.learners[1].inject_fault.remote("nan_gradient"))
    m = engine.step()
    assert m["meta/skipped"] == 1 and m["meta/skipped_total"] == skipped + 1
    for a, b in zip(jax.tree.leaves((eta, opt)), jax.tree.leaves((engine.eta, engine.held.opt_state))):
        assert np.array_equal(np.asarray(a), np.asarray(b))  # not applied
    m = engine.step()
    assert m["meta/skipped"] == 0 and m["meta/skipped_total"] == skipped + 1
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(eta), jax.tree.leaves(engine.eta)))


def test_sigkilled_train_resumes_from_the_last_complete_checkpoint(ray_cluster, tmp_path):
    """`groove train` killed with SIGKILL mid-run (no handler runs, maybe mid-save):
    ``--resume`` continues from the newest complete checkpoint, into the same MLflow run,
    and ends in exactly the state of an uninterrupted run."""
    from mlflow import MlflowClient

    from services.cli import main

    uri = fresh_store(tmp_path / "mlflow.db")
    ckpt = tmp_path / "ckpt"
    address = ray_cluster.get_runtime_context().gcs_address
    code, out, _ = signal_console_train(
        ["--preset", "smoke", "--max-steps", "100000", "-o", "checkpoint_every=2",
         "--address", address, "--tracking-uri", uri, "--checkpoint-dir", str(ckpt)],
        ready=lambda: (ckpt / "2").is_dir(), sig=signal.SIGKILL, timeout=60,
    )
    assert code == -signal.SIGKILL
    run_id = re.search(r"MLflow run ([0-9a-f]{32})", out).group(1)
    last = Checkpointer(ckpt).steps()[-1]
    assert last >= 2
    total = last + 2

    # Resubmitted without the run id: the experiment's newest run with a checkpoint.
    code = main(["train", "--resume", "latest", "--experiment", "groove-smoke", "--tracking-uri", uri,
                 "--max-steps", str(total)])
    assert code == 0
    job = config.resolve("smoke")
    trainer = trainer_for(job.global_core())
    got = Checkpointer(ckpt).restore(trainer.abstract_state())
    assert got.step == total and got.meta["run_id"] == run_id
    want = trainer.init()
    for _ in range(total):
        want, _ = trainer.step(want)
    for x, y in zip(jax.tree.leaves(want), jax.tree.leaves(got.state)):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    client = MlflowClient(uri)
    assert client.get_run(run_id).info.status == "FINISHED"
    # The steps after the last checkpoint ran twice but are logged once.
    assert sorted(m.step for m in client.get_metric_history(run_id, "meta/loss")) == list(range(1, total + 1))


def test_a_resumed_run_counts_faults_on_from_its_checkpoint(engine, job, tmp_path):
    """The fault counters go into the checkpoint and a resumed engine goes on from them, so
    MLflow's `fault/*` series of a resumed run never drop back to 0."""
    from services.training.coordinator import Coordinator

    engine.step()
    counts = engine.fault_counts()
    assert counts["learners_replaced"] >= 1 and counts["buffer_restores"] >= 1  # the kills above
    checkpointer = Checkpointer(tmp_path / "run")
    coordinator = Coordinator(job, checkpointer, engine=engine)
    step = coordinator.checkpoint()
    checkpointer.wait()
    assert checkpointer.latest_meta()["fault_counts"] == counts

    log = engine.workers.log
    log.learners_replaced = log.buffer_restores = log.scorers_replaced_before = 0
    assert Coordinator(job, checkpointer, engine=engine).start_from_checkpoint() == step
    m = engine.step()
    assert m["fault/learners_replaced"] >= counts["learners_replaced"]
    assert m["fault/buffer_restores"] >= counts["buffer_restores"]
    assert m["scorer/replaced"] >= counts["scorers_replaced"]
    checkpointer.close()
