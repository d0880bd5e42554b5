"""Scaling of the Ray engine with the number of learners; one JSON line per figure.

    python benchmarks/scaling.py [--learners 1 2 4 8] [--preset cpu]
                                 [--per-learner 16] [--steps 16] [--warmup 8]
                                 [--scorers 1] [-o KEY=VALUE ...]

For each N the run `groove train` assembles (`services.training.run.TrainingRun`, no
tracker), with a `RayEngine` of N learners × ``--per-learner`` lifetimes (data-parallel,
as ``--num-learners``: the work grows with N), runs ``--warmup`` meta-steps (compilation)
and then ``--steps`` timed ones, each followed by what `Coordinator.run` does with a
step's metrics (the logging window and a queue put to the tracker). On a machine with
fewer cores than learners the learners get fractional CPUs and share the cores.

The default learner is the `cpu` preset's: the configuration that meta-trains on a
2-core machine (16 lifetimes × 32 envs, T = 20, K = 5, LSTM 64). ``--preset smoke
--per-learner 2`` makes the learners' work tiny, which shows the coordinator's fixed
per-step costs at their largest share.

Figures, per N:
  scaling_meta_steps_per_s        timed meta-steps ÷ their wall time
  scaling_lifetime_updates_per_s  lifetimes × K agent updates per second (the work rate)
  scaling_coordinator_overhead    Σ (step time − slowest learner's jitted work − time
                                  the buffer waited for antagonist scores) ÷ Σ step time:
                                  the share of a meta-step the coordinator's own work
                                  takes — dispatch and gathering (Ray calls, object
                                  transfers), averaging and applying the gradient, the
                                  buffer call and routing levels, metrics, logging
  scaling_score_waits             lookups that had to wait for an antagonist score (a
                                  lifetime that ended before its level's score was in)
  scaling_score_wait_fraction     Σ time those lookups waited ÷ Σ step time: not the
                                  coordinator's work but the scorer pool falling behind
                                  (more scorers, or cores for them, remove it)
  scaling_outside_learners_fraction  the two together: Σ (step − slowest learner) ÷ Σ step
  scaling_phase_seconds           mean seconds per step of each coordinator phase
                                  (config.phase names it; see `ray_engine.RayEngine.step`)
The learners time their own jitted work (``block_until_ready`` around the restarts of their
rows, the meta-gradient and the evaluation of the rows that end)
and return it with their gradient.
"""

from __future__ import annotations

import argparse
import os
import queue
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import emit  # noqa: E402


def measure(n: int, args) -> None:
    from services.config import job as config
    from services.training.coordinator import _Window
    from services.training.run import TrainingRun

    job = config.resolve(
        args.preset,
        overrides=[
            *args.override,
            f"lifetimes_per_learner={args.per_learner}",
            f"num_lifetimes={n * args.per_learner}",
            f"num_scorers={args.scorers}",
            "learner_backend=ray",  # Ray learners at N = 1 too, as `--num-learners` gives from 2
        ],
        flags={"num_learners": n},
    )
    # The run `groove train` assembles, without a tracker; its checkpoints go to a scratch directory.
    scratch = Path(tempfile.mkdtemp(prefix="groove-scaling-ckpt-", dir="/tmp"))
    run = TrainingRun.assemble(job, scratch)
    engine = run.engine
    try:
        run.start(resume=False)
        for _ in range(args.warmup):
            engine.step()
        window = _Window(engine.trainer.transitions_per_step())
        log = queue.Queue()  # stands in for the tracker's queue
        step_s, learner_s, phases = [], [], {}
        stats0 = engine.workers.call_buffer("stats")
        for _ in range(args.steps):
            t0 = time.perf_counter()
            metrics = engine.step()
            window.add(metrics, time.perf_counter() - t0)
            log.put(window.flush())
            step_s.append(time.perf_counter() - t0)
            learner_s.append(engine.timings["learner_max"])
            for k, v in engine.timings.items():
                phases[k] = phases.get(k, 0.0) + v  # a phase a step skipped counts 0
        stats1 = engine.workers.call_buffer("stats")
        waits = stats1["scorer/waits"] - stats0["scorer/waits"]
        wait_s = stats1["scorer/wait_s"] - stats0["scorer/wait_s"]
    finally:
        run.close()
        shutil.rmtree(scratch, ignore_errors=True)
    total = float(np.sum(step_s))
    cfg = {
        "learners": n,
        "lifetimes_per_learner": args.per_learner,
        "preset": args.preset,
        "overrides": args.override,
        "scorers": args.scorers,
        "steps": args.steps,
        "cpus_per_actor": engine.workers.cpu_share,
    }
    k = job.meta.num_inner_updates
    emit("scaling_meta_steps_per_s", args.steps / total, "meta-steps/s", **cfg)
    emit("scaling_lifetime_updates_per_s", args.steps * job.total_lifetimes * k / total, "agent updates/s", **cfg)
    outside = total - float(np.sum(learner_s))
    emit("scaling_coordinator_overhead", (outside - wait_s) / total, "fraction of step time", **cfg,
         step_s=total / args.steps, learner_jit_s=float(np.mean(learner_s)))
    emit("scaling_score_waits", waits, "steps that waited for an antagonist score", **cfg)
    emit("scaling_score_wait_fraction", wait_s / total, "fraction of step time", **cfg)
    emit("scaling_outside_learners_fraction", outside / total, "fraction of step time", **cfg)
    for name, total_s in sorted(phases.items()):
        emit("scaling_phase_seconds", total_s / args.steps, "s/step", **cfg, phase=name)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--learners", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--per-learner", type=int, default=16)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--warmup", type=int, default=8)
    p.add_argument("--scorers", type=int, default=1)
    p.add_argument("-o", "--override", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--num-cpus", type=int, default=os.cpu_count())
    args = p.parse_args(argv)

    from services.runtime.cluster import loopback_ray

    loopback_ray()  # before ray is imported: every server of this cluster on 127.0.0.1
    import ray

    from services.runtime import paths

    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(paths.groove_home() / "jax_cache"))  # groove's own
    temp = tempfile.mkdtemp(prefix="groove-scaling-", dir="/tmp")
    ray.init(num_cpus=args.num_cpus, include_dashboard=False, _temp_dir=temp, log_to_driver=False,
             _node_ip_address="127.0.0.1")
    try:
        for n in args.learners:
            measure(n, args)
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
