"""One full meta-step at a preset's shape (by default the paper's: 512 lifetimes × 64 envs,
LSTM 256, lifetime minibatches of 32 with remat), uniform scoring; one JSON line per figure.

    python benchmarks/paper_step.py [--preset paper] [-o KEY=VALUE ...] [--steps 1] [--no-halves]

Figures:
  advance_compile_s         compiling the learner phase's jitted advance (K agent updates of
                            every lifetime and the meta-gradient), which dominates a step's compile
  xla_peak_estimate_gib     XLA's memory analysis of that compiled function: argument + output
                            + temporaries − aliased, at the preset's own table size
  xla_gflop_lower_bound     its HLO cost analysis (where the backend reports one); XLA counts
                            a while loop's body once, not once per trip, so with the scans
                            over updates, steps and minibatches this is far below the step's FLOPs
  first_step_s, meta_step_s the first meta-step (the smaller jits compile in it) and the mean of
                            the rest (``--steps`` > 1), each a whole `MetaTrainer.step`
  lpg_transitions_per_s     agent env-steps of a meta-step ÷ its time
  peak_rss_gib              the process's peak resident memory (ru_maxrss)
  device_peak_gib           the accelerator's own peak (``memory_stats``; GPUs only)
  halves_max_rel_err        the meta-gradient of all lifetimes (Σ g / n) against the same
                            gradient computed as two halves at their global rows, summed and
                            divided by the summed counts: the largest |a − b| / max|a| over
                            η's leaves; ``halves_allclose`` is it at rtol 1e-4 (and finite)

Uniform scoring and no A2C-normalised return tracking (``track_normalized_return``
off), so that no antagonists are trained: at the paper's shape that would be 1,024 A2C
runs of up to 2,500 updates before the first step, and the curriculum is not what is
measured. Runs on `groove_core` and the presets alone: no Ray, MLflow or gymnax.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import jax
import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from env_throughput import emit  # noqa: E402

from groove_core.metatrain import MetaTrainer  # noqa: E402
from groove_core.phases import take  # noqa: E402
from services.config import job as config  # noqa: E402  (presets and validation only: yaml, no Ray or MLflow)

GIB = 1 << 30


def _cost(compiled) -> float | None:
    try:
        cost = compiled.cost_analysis()
    except Exception:  # some backends have none
        return None
    if isinstance(cost, (list, tuple)):  # older JAX: one dict per computation
        cost = cost[0] if cost else {}
    flops = (cost or {}).get("flops")
    return None if flops is None else float(flops)


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB  # KiB on Linux


def halves_check(trainer: MetaTrainer, state, rtol: float = 1e-4) -> tuple[float, bool]:
    """The learner phase's gradient over all rows against two halves at their global rows."""
    learner, life, key = trainer.learner, state.lifetimes, jax.random.PRNGKey(7)
    whole, n, *_ = learner.step(state.eta, life, key)
    half = life.size // 2
    g_lo, n_lo, *_ = learner.step(state.eta, take(life, slice(0, half)), key, offset=0)
    g_hi, n_hi, *_ = learner.step(state.eta, take(life, slice(half, life.size)), key, offset=half)
    worst, close = 0.0, True
    for a, lo, hi in zip(jax.tree.leaves(whole), jax.tree.leaves(g_lo), jax.tree.leaves(g_hi)):
        a = np.asarray(a, np.float64) / n
        b = (np.asarray(lo, np.float64) + np.asarray(hi, np.float64)) / (n_lo + n_hi)
        scale = max(float(np.max(np.abs(a))), 1e-30)
        worst = max(worst, float(np.max(np.abs(a - b))) / scale)
        close &= bool(np.all(np.isfinite(a))) and bool(np.allclose(a, b, rtol=rtol, atol=rtol * scale))
    return worst, close


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper", choices=config.PRESETS)
    p.add_argument("-o", "--override", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    p.add_argument("--steps", type=int, default=1, help="meta-steps to run (the first includes small compiles)")
    p.add_argument("--no-halves", action="store_true", help="skip the two-halves gradient check")
    args = p.parse_args(argv)
    job = config.resolve(args.preset, None, ["curriculum.score=uniform", "track_normalized_return=false",
                                             *args.overrides], {})
    cfg = job.core()
    trainer = MetaTrainer(cfg)
    m = cfg.meta
    shape = dict(preset=args.preset, lifetimes=cfg.num_lifetimes, envs=m.num_envs, K=m.num_inner_updates,
                 T=m.rollout_len, cell=f"{cfg.lpg.cell}{cfg.lpg.hidden}", lifetime_minibatch=m.lifetime_minibatch,
                 remat=m.remat, table=f"{trainer.env.table_size}x{trainer.env.table_size}x2^{trainer.env.table_objects}",
                 overrides=args.overrides)

    t = time.perf_counter()
    state = trainer.init()
    jax.block_until_ready(state)
    emit("init_s", round(time.perf_counter() - t, 2), "s", **shape)

    rows = jax.numpy.arange(cfg.num_lifetimes, dtype=jax.numpy.int32)
    t = time.perf_counter()
    compiled = trainer.learner._advance.lower(state.eta, state.lifetimes, jax.random.PRNGKey(0), rows).compile()
    emit("advance_compile_s", round(time.perf_counter() - t, 1), "s", **shape)
    mem = compiled.memory_analysis()
    if mem is not None:
        peak = mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes - mem.alias_size_in_bytes
        emit("xla_peak_estimate_gib", round(peak / GIB, 3), "GiB", temp_gib=round(mem.temp_size_in_bytes / GIB, 3), **shape)
    flops = _cost(compiled)
    if flops is not None:
        emit("xla_gflop_lower_bound", round(flops / 1e9, 4), "GFLOP", **shape)
    del compiled

    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        state, metrics = trainer.step(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t)
    emit("first_step_s", round(times[0], 2), "s", grad_norm=round(float(metrics["meta/grad_norm"]), 6), **shape)
    step_s = float(np.mean(times[1:])) if len(times) > 1 else times[0]
    if len(times) > 1:
        emit("meta_step_s", round(step_s, 3), "s", steps=len(times) - 1, **shape)
    emit("lpg_transitions_per_s", round(trainer.transitions_per_step() / step_s), "1/s",
         measured_on="meta_step_s" if len(times) > 1 else "first_step_s", **shape)
    if not np.isfinite(float(metrics["meta/grad_norm"])):
        raise SystemExit("the meta-gradient is not finite")

    if not args.no_halves:
        t = time.perf_counter()
        worst, close = halves_check(trainer, state)
        emit("halves_max_rel_err", worst, "1", halves_allclose=close, seconds=round(time.perf_counter() - t, 1), **shape)
        if not close:
            raise SystemExit(f"two halves disagree with the whole batch: max relative error {worst:.3g}")

    emit("peak_rss_gib", round(_rss_gib(), 3), "GiB", **shape)
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        emit("device_peak_gib", round(stats["peak_bytes_in_use"] / GIB, 3), "GiB", **shape)


if __name__ == "__main__":
    main()
