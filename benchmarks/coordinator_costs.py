"""What the coordinator and the buffer do per meta-step, timed at the paper's shapes;
one JSON line per figure.

    python benchmarks/coordinator_costs.py [--learners 8] [--ended 15] [--repeats 20]

The `paper` preset with ``--learners`` N data-parallel learners (L = N × 512 lifetimes,
buffer capacity 4000, LSTM 256). The buffer is first filled to capacity with generated
levels and random scores, so the rank and staleness distributions, the duplicate check
and the antagonist cache run at full size. ``--ended`` is the number of lifetimes that
end in a step (≈ 1.86 per learner at the paper's lifetime range: see docs/cluster.md).
Every figure is the median of ``--repeats`` calls after one that compiles.

Figures:
  coordinator_sum_gradients_s      Σᵢ gᵢ of N summed meta-gradients (float64, host)
  coordinator_apply_s              the jitted mean, clip, Adam and non-finite guard on η
  buffer_curriculum_phase_s        the buffer call's core (`Curriculum.phase`): score the
                                   ended lifetimes, report them, hand out their levels
  buffer_cache_lookup_s            the antagonist returns of the ended lifetimes' levels
  buffer_cache_refresh_s           plan a refresh (prune to the live ids, book the runs), fold its returns in
  meta_gradient_bytes              η's size in float32 (one meta-gradient)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import emit  # noqa: E402


def median_seconds(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compiles
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def filled_buffer(trainer, key):
    """The buffer at capacity: generated levels with random scores, reported in chunks."""
    sampler = trainer.curriculum.sampler
    cap, L = sampler.capacity, trainer.cfg.num_lifetimes
    buffer = sampler.init(trainer.generate(jax.random.PRNGKey(0)), L)
    k_levels, k_scores = jax.random.split(key)
    levels = jax.jit(jax.vmap(trainer.generate))(jax.random.split(k_levels, cap))
    scores = np.asarray(jax.random.normal(k_scores, (cap,)), np.float32)
    report = jax.jit(sampler.report_batch)
    chunk = 500
    for start in range(0, cap, chunk):
        idx = np.arange(start, min(start + chunk, cap))
        pad = np.concatenate([idx, np.full(chunk - idx.size, idx[0])])
        valid = np.arange(chunk) < idx.size
        buffer, _ = report(
            buffer, jax.tree.map(lambda a: a[pad], levels), jnp.asarray(scores[pad]), jnp.asarray(pad, jnp.int32), valid
        )
    # Every row holds a level: the first L stored ones (so replays must avoid them).
    buffer = buffer.replace(next_id=jnp.int32(cap), live_ids=jnp.arange(L, dtype=jnp.int32) % cap)
    return buffer, levels


def main(argv=None) -> None:
    from groove_core.lpg.network import init_lpg
    from groove_core.metatrain import trainer_for
    from groove_core.phases import pad_rows, sum_gradients, take
    from groove_core.records import AntagonistRefresh, Ended, Restarts
    from services.config import job as config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--learners", type=int, default=8)
    p.add_argument("--ended", type=int, default=15)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)

    job = config.resolve("paper", flags={"num_learners": args.learners})
    trainer = trainer_for(job.global_core())
    curriculum = trainer.curriculum
    cap = curriculum.sampler.capacity
    L, n = job.total_lifetimes, args.ended
    cfg = {"preset": "paper", "learners": args.learners, "lifetimes": L, "ended": n,
           "capacity": cap, "repeats": args.repeats}
    rng = np.random.default_rng(0)

    # -- η: adding N gradients and applying them -------------------------------------
    eta = jax.device_get(init_lpg(jax.random.PRNGKey(0), trainer.rule))
    grads = [jax.tree.map(lambda a: rng.normal(size=a.shape).astype(a.dtype), eta) for _ in range(args.learners)]
    emit("coordinator_sum_gradients_s", median_seconds(lambda: sum_gradients(grads), args.repeats), "s", **cfg)
    apply = jax.jit(trainer.apply_gradient)  # what RayEngine jits
    opt_state = trainer.optimizer.init(eta)
    emit("coordinator_apply_s", median_seconds(lambda: apply(eta, opt_state, grads[0], L), args.repeats), "s", **cfg)
    size = sum(np.asarray(a).size * 4 for a in jax.tree.leaves(eta))
    emit("meta_gradient_bytes", float(size), "bytes", **cfg)

    # -- the buffer call ---------------------------------------------------------------
    buffer, stored = filled_buffer(trainer, jax.random.PRNGKey(1))
    rows = np.sort(rng.choice(min(cap, L), n, replace=False)).astype(np.int32)  # rows hold levels id = row
    padded, valid = pad_rows(rows)
    f = lambda lo, hi: rng.uniform(lo, hi, padded.size).astype(np.float32)  # noqa: E731
    ended = Ended(rows=padded, valid=valid, evaluated=valid, report=valid, level_ids=padded,
                  levels=take(stored, padded), final_return=f(0, 1), random_return=f(0, 0.1),
                  optimal_return=f(1, 2), pvl=f(0, 1), l1_value_loss=f(0, 1))
    cache = _full_cache(trainer, L)
    keys = iter(jax.random.split(jax.random.PRNGKey(2), args.repeats + 1))

    def curriculum_phase():
        # The same buffer each time: a step's cost, not a run's drift.
        return curriculum.phase(buffer, cache, ended, next(keys))[0]

    emit("buffer_curriculum_phase_s", median_seconds(curriculum_phase, args.repeats), "s", **cfg)
    emit("buffer_cache_lookup_s", median_seconds(lambda: curriculum.cache_lookup(cache, rows), args.repeats), "s", **cfg)
    live = np.arange(cap, cap + L, dtype=np.int32)
    keep = np.concatenate([np.asarray(buffer.ids), live])
    handed = Restarts(rows=padded, valid=valid, levels=take(stored, padded), level_ids=live[: padded.size],
                      key=jax.random.PRNGKey(3))
    request = AntagonistRefresh(jax.random.PRNGKey(4), keep, handed, np.zeros(padded.size, bool))

    def refresh():
        # What the buffer actor does per step beside the phase (the training is the scorers'):
        # plan the refresh (prune, book the runs), and fold one job's returns in.
        planned, job = curriculum.plan(cache, request)
        if job is None:
            return planned
        return curriculum.fold(planned, job, rng.normal(size=job.run_ids.size).astype(np.float32))

    emit("buffer_cache_refresh_s", median_seconds(refresh, args.repeats), "s", **cfg)


def _full_cache(trainer, num_lifetimes: int):
    """The antagonist cache as a long run holds it: every stored and live level scored."""
    from groove_core.curriculum import antagonist_cache

    curriculum = trainer.curriculum
    cap = curriculum.sampler.capacity
    cache = antagonist_cache.init(curriculum.cache_capacity)
    ids = np.arange(cap + num_lifetimes, dtype=np.int32)
    cache = antagonist_cache.reserve(cache, ids, np.ones(ids.size, np.int32))
    return antagonist_cache.fold(cache, ids, np.zeros(ids.size, np.float32))


if __name__ == "__main__":
    main()
