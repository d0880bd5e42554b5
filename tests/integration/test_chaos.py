"""Chaos under load, behind `slow`:

    python -m pytest -m slow -s tests/integration/test_chaos.py

8 smoke-sized Ray learners (4 lifetimes each) run 150 meta-steps of `groove train` against
a loopback head of their own (token auth on), while a seeded schedule SIGKILLs learner
actors, the scorer, the buffer actor, and once the driver, which is then resubmitted with
``--resume latest``. The schedule is keyed by progress (the run's per-step raw series),
not by wall time, and each kill waits until the run has recovered from the last one (its
fault counter moved), so one seed gives the same kinds of kill at about the same steps.

At the end: every meta-step was applied exactly once, no metric has two points at one
step, the buffer holds no level twice, and the antagonist cache agrees with the returns
recomputed here with the keys the scorers used (`tests/chaos_checks.py`). The counts go
out as one JSON line (stdout, and ``$GROOVE_CHAOS_REPORT`` when set).
``GROOVE_CHAOS_STEPS`` and ``GROOVE_CHAOS_SEED`` change the run's length and schedule.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from chaos_checks import check_antagonists, init_job, level_rows, read_jobs, stored_levels
from loopback_head import BIN, LoopbackHead

STEPS = int(os.environ.get("GROOVE_CHAOS_STEPS", "150"))
SEED = int(os.environ.get("GROOVE_CHAOS_SEED", "0"))
LEARNERS = 8
CHECKPOINT_EVERY = 10
EXPERIMENT = "groove-chaos"
KILLS = ("learner",) * 4 + ("scorer",) * 2 + ("buffer",) * 2 + ("driver",)
ACTOR = {"learner": ("LearnerWorker", LEARNERS), "scorer": ("Scorer", 1), "buffer": ("LevelBufferWorker", 1)}
# The counter that shows a kill was recovered from (in the step rows of the raw series).
COUNTER = {"learner": "fault/learners_replaced", "buffer": "fault/buffer_restores", "scorer": "scorer/replaced"}
STALL_S = 900  # no progress for this long: the run is stuck, and the test says where

pytestmark = pytest.mark.slow


def schedule(rng: random.Random, steps: int) -> list[tuple[int, str]]:
    """``(step, kind)``: every kind of `KILLS` once, shuffled, spread over the run."""
    kinds = list(KILLS)
    rng.shuffle(kinds)
    gap = (steps - 14) / len(kinds)
    return [(6 + int(i * gap) + rng.randrange(max(1, int(gap) - 1)), kind) for i, kind in enumerate(kinds)]


def raw_rows(ckpt: Path) -> list[dict]:
    from services.tracking import raw_series

    return raw_series.read(ckpt / "artifacts" / "series" / ("." + raw_series.NAME))


class Driver:
    """One `groove train` process, its output in files (a pipe could fill and block it)."""

    def __init__(self, argv: list[str], env: dict, root: Path, name: str):
        self.out, self.err = root / f"{name}.out", root / f"{name}.err"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen([str(BIN / "groove"), "train", *argv], stdout=out, stderr=err, env=env)

    def tail(self) -> str:
        return self.out.read_text()[-2000:] + self.err.read_text()[-3000:]


def test_chaos_under_load(tmp_path, capsys):
    from mlflow import MlflowClient

    from services import checkpoints
    from services.config import job as config
    from services.runtime import paths
    from services.training.scorers import JOURNAL_ENV

    t_start = time.monotonic()
    rng = random.Random(SEED)
    plan = schedule(rng, STEPS)
    journal = tmp_path / "journal"
    journal.mkdir()
    cache_dir = jax.config.jax_compilation_cache_dir or ""
    head = LoopbackHead(num_cpus=2, env={JOURNAL_ENV: str(journal), "JAX_COMPILATION_CACHE_DIR": cache_dir})
    uri, ckpt = paths.sqlite_uri(tmp_path / "mlflow.db"), tmp_path / "ckpt"
    env = head.client_env(JAX_COMPILATION_CACHE_DIR=cache_dir, PYTHONUNBUFFERED="1", GROOVE_HOME=str(tmp_path / "home"))
    common = ["--address", head.address, "--tracking-uri", uri]
    drivers: list[Driver] = []
    kills = {kind: 0 for kind in ("learner", "scorer", "buffer", "driver")}
    segments: list[list[dict]] = []  # the raw rows of each driver process, as it left them
    log = []
    try:
        head.wait_ready()
        drivers.append(Driver(
            ["--preset", "smoke", "--num-learners", str(LEARNERS), "-o", "learner_backend=ray",
             "--max-steps", str(STEPS), "--checkpoint-every", str(CHECKPOINT_EVERY), "--experiment", EXPERIMENT,
             "--checkpoint-dir", str(ckpt), *common], env, tmp_path, "driver0"))
        pending = list(plan)
        wait_for = None  # (counter, value before the kill) that shows the last kill recovered
        gate = 0  # no kill until a step past this one: after the driver's, one the resumed driver took
        last_step, last_progress = 0, time.monotonic()
        while True:
            proc = drivers[-1].proc
            if proc.poll() is not None:
                assert proc.returncode == 0, drivers[-1].tail()
                break
            rows = raw_rows(ckpt)
            step = rows[-1]["step"] if rows else 0
            if step != last_step:
                last_step, last_progress = step, time.monotonic()
            assert time.monotonic() - last_progress < STALL_S, f"no step for {STALL_S} s at {step}: {drivers[-1].tail()}"
            if wait_for is not None and rows:
                counter, before = wait_for
                if rows[-1]["metrics"].get(counter, 0) > before:
                    wait_for = None
            if not pending or wait_for is not None or step <= gate or step < pending[0][0]:
                time.sleep(0.5)
                continue
            kind = pending[0][1]
            if kind == "driver":
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                segments.append(raw_rows(ckpt))
                killed_at = gate = segments[-1][-1]["step"]
                # Resubmitted as a job whose driver died would be: without knowing the run id.
                drivers.append(Driver(["--resume", "latest", "--experiment", EXPERIMENT, *common], env, tmp_path,
                                      f"driver{len(drivers)}"))
            else:
                cls, expected = ACTOR[kind]
                pids = head.actor_pids(cls)
                if len(pids) != expected:  # a replacement still starting, or a dead driver's actors still going
                    time.sleep(0.5)
                    continue
                target = rng.choice(pids)
                os.kill(target, signal.SIGKILL)
                counter = COUNTER[kind]
                wait_for = (counter, rows[-1]["metrics"].get(counter, 0) if rows else 0)
            kills[kind] += 1
            log.append((step, kind))
            pending.pop(0)
        assert not pending, f"the run ended before the kills at {pending}"
        rows = raw_rows(ckpt)
    finally:
        for d in drivers:
            if d.proc.poll() is None:
                d.proc.kill()
        head.stop()
    resumed_at = int(re.search(r"resumed at meta-step (\d+)", drivers[-1].out.read_text()).group(1))
    # The resumed driver kept the first one's rows up to its checkpoint and wrote the rest.
    segments.append([r for r in rows if r["step"] > resumed_at])
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))

    client = MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name(EXPERIMENT).experiment_id])
    assert run.info.status == "FINISHED"

    # Every meta-step applied exactly once: the step counter, one raw row and one MLflow
    # point per step, and Adam's own count of the updates it applied.
    saved = checkpoints.Checkpointer(ckpt)
    job = config.from_dict(saved.latest_meta()["config"])
    final = saved.restore(checkpoints.abstract_state(job))
    state = final.state
    assert final.step == int(state.step) == STEPS and final.meta["run_id"] == run.info.run_id
    counts = {jax.tree_util.keystr(p): int(v) for p, v in jax.tree_util.tree_flatten_with_path(state.opt_state)[0]
              if jax.tree_util.keystr(p).endswith(".count")}
    assert counts and set(counts.values()) == {STEPS - int(state.skipped_steps)}, counts
    assert sorted(m.step for m in client.get_metric_history(run.info.run_id, "meta/loss")) == list(range(1, STEPS + 1))
    # No metric holds two points at one step.
    for key in run.data.metrics:
        steps = [m.step for m in client.get_metric_history(run.info.run_id, key)]
        assert len(steps) == len(set(steps)), (key, sorted(s for s in set(steps) if steps.count(s) > 1))

    # The buffer holds no level twice (by contents, and by id).
    ids, contents = stored_levels(state.buffer)
    assert len(set(ids.tolist())) == ids.size and len(set(contents)) == len(contents)

    # The antagonist cache agrees with the returns recomputed with the scorers' keys, on a
    # sample of the levels it must hold (stored and in flight).
    from groove_core.metatrain import trainer_for

    live = dict(zip(np.asarray(state.lifetimes.level_ids).tolist(), level_rows(state.lifetimes.levels)))
    levels = {**dict(zip(ids.tolist(), contents)), **live}
    sample = {i: levels[i] for i in rng.sample(sorted(levels), min(8, len(levels)))}
    treedef = jax.tree.structure(state.buffer.levels)
    trainer = trainer_for(job.global_core())
    jobs = [init_job(trainer), *read_jobs(journal, treedef)]
    antagonists = check_antagonists(trainer.curriculum, state.cache, sample, jobs)

    # What the fault counters say. The resumed driver's go on from its checkpoint's, which
    # its "resumed at" line gives: the first process counted up to its last row, the second
    # added what it counted past the checkpoint's value.
    carried = {k.replace(" ", "_"): int(v) for k, v in re.findall(
        r"(learners replaced|buffer restores|scorers replaced) (\d+)", drivers[-1].out.read_text())}
    counter_of = {"fault/learners_replaced": "learners_replaced", "fault/buffer_restores": "buffer_restores",
                  "scorer/replaced": "scorers_replaced"}

    def added(key):
        first, second = segments
        last = lambda rows: int(rows[-1]["metrics"].get(key, 0)) if rows else None  # noqa: E731
        return last(first) + (last(second) - carried.get(counter_of[key], 0) if second else 0)

    replaced, restores = added("fault/learners_replaced"), added("fault/buffer_restores")
    lost = sum(int(r["metrics"].get("fault/lost_lifetimes", 0)) for rows in segments for r in rows)
    report = {
        "figure": "chaos", "seed": SEED, "meta_steps": STEPS, "learners": LEARNERS,
        "lifetimes_per_learner": job.per_learner, "checkpoint_every": CHECKPOINT_EVERY,
        "kills": kills, "schedule": log,
        "driver_killed_after_step": killed_at, "resumed_at_step": resumed_at, "steps_redone": killed_at - resumed_at,
        "learners_replaced": replaced, "buffer_restores": restores,
        "scorer_replacements": added("scorer/replaced"),
        "lifetimes_restarted": replaced * job.per_learner, "lost_lifetimes_in_step_rows": lost,
        "skipped_steps": int(state.skipped_steps), "antagonist_check": antagonists,
        "wall_s": round(time.monotonic() - t_start, 1), "load_avg_1m": round(os.getloadavg()[0], 1),
    }
    line = json.dumps(report)
    with capsys.disabled():
        print("\n" + line)
    if os.environ.get("GROOVE_CHAOS_REPORT"):
        Path(os.environ["GROOVE_CHAOS_REPORT"]).write_text(line + "\n")
    # Every kill was seen and recovered from: one replacement per learner killed, one
    # restore per buffer killed. A buffer killed takes the scorers it had started in place
    # of dead ones with it (it owns them), and its successor replaces those once more.
    assert replaced == kills["learner"] and restores == kills["buffer"], report
    assert report["scorer_replacements"] >= kills["scorer"] and kills["driver"] == 1
    assert antagonists["levels"] >= 1 and antagonists["all_runs"] >= 1
