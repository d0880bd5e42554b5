"""Meta-step throughput of the single-process loop; one JSON line per figure.

    python benchmarks/meta_step.py [--lifetimes 16] [--envs 16] [--lifetime 250]
                                   [--steps 30] [--cells gru,lstm] [--scores uniform,algorithmic_regret]
                                   [--antagonist-seeds N]

The default configuration is the one the public implementation was measured at on this
CPU (16 lifetimes × 16 envs, lifetime 250 updates, K = 5, 20-step rollouts, 256 units):
3.36 s per meta-step with uniform scoring, 34.6 s with algorithmic regret. Levels come
from the public code's random distribution; tabular tables are sized to it.

Figures per (cell, score):
  meta_step_compile_s       first meta-step (compile of the jitted meta-gradient)
  meta_step_s               mean wall time of a whole meta-step after compilation,
                            including evaluation of ended lifetimes, buffer updates and —
                            for algorithmic regret — the A2C antagonists of new levels,
                            so their cost is amortised over the steps measured
  meta_step_median_s        the median of the same steps, each timed on its own (less
                            moved by a few steps that another job slowed)
  meta_step_cpu_s           the process's CPU seconds (all threads) per step: on a shared
                            machine it moves less with the other jobs than wall time does
  meta_steps_per_s, lpg_transitions_per_s
  speedup_vs_reference      3.36 s (uniform) or 34.6 s (regret) ÷ meta_step_s
  peak_rss_gib              the process's peak resident memory so far
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time

import jax

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from env_throughput import emit  # noqa: E402

from groove_core.envs.levels import LevelDistribution  # noqa: E402
from groove_core.lpg.meta import MetaConfig  # noqa: E402
from groove_core.lpg.rule import LPGRule  # noqa: E402
from groove_core.metatrain import AntagonistConfig, CurriculumConfig, MetaTrainConfig, MetaTrainer  # noqa: E402

REFERENCE_S = {"uniform": 3.36, "algorithmic_regret": 34.6}


def measure(cell: str, score: str, args) -> None:
    cfg = MetaTrainConfig(
        num_lifetimes=args.lifetimes,
        meta=MetaConfig(num_envs=args.envs),
        lpg=LPGRule(hidden=args.hidden, cell=cell),
        levels=LevelDistribution(lifetime_range=(args.lifetime, args.lifetime)),
        curriculum=CurriculumConfig(score=score, capacity=4000),
        antagonist=AntagonistConfig() if args.antagonist_seeds is None else AntagonistConfig(
            seeds=args.antagonist_seeds, max_seeds=args.antagonist_seeds),
        # The reference tracks no A2C-normalised return under uniform scoring; neither do we here.
        track_normalized_return=False,
    )
    trainer = MetaTrainer(cfg)
    t = time.perf_counter()
    state = trainer.init()
    jax.block_until_ready(state.eta)
    init_s = time.perf_counter() - t
    t = time.perf_counter()
    state, _ = trainer.step(state)
    jax.block_until_ready(state.eta)
    compile_s = time.perf_counter() - t
    # Warm the per-bucket compilations (evaluation, antagonists) before timing.
    for _ in range(args.warmup):
        state, _ = trainer.step(state)
    jax.block_until_ready(state.eta)
    each = []
    t, cpu = time.perf_counter(), time.process_time()
    for _ in range(args.steps):
        t_step = time.perf_counter()
        state, _ = trainer.step(state)
        jax.block_until_ready(state.eta)
        each.append(time.perf_counter() - t_step)
    step_s = (time.perf_counter() - t) / args.steps
    cpu_s = (time.process_time() - cpu) / args.steps
    conf = dict(cell=cell, score=score, antagonist_seeds=cfg.antagonist.seeds, lifetimes=args.lifetimes, envs=args.envs, lifetime=args.lifetime,
                hidden=args.hidden, K=cfg.meta.num_inner_updates, T=cfg.meta.rollout_len, steps=args.steps)
    emit("meta_init_s", init_s, "s", **conf)
    emit("meta_step_compile_s", compile_s, "s", **conf)
    emit("meta_step_s", step_s, "s", **conf)
    emit("meta_step_median_s", statistics.median(each), "s", **conf)
    emit("meta_step_cpu_s", cpu_s, "s", **conf)
    emit("meta_steps_per_s", 1.0 / step_s, "1/s", **conf)
    emit("lpg_transitions_per_s", trainer.transitions_per_step() / step_s, "transitions/s", **conf)
    emit("speedup_vs_reference", REFERENCE_S[score] / step_s, "x", reference_s=REFERENCE_S[score], **conf)
    emit("peak_rss_gib", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, "GiB", **conf)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lifetimes", type=int, default=16)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--lifetime", type=int, default=250)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--cells", default="gru,lstm")
    p.add_argument("--scores", default="uniform,algorithmic_regret")
    p.add_argument("--antagonist-seeds", type=int, default=None,
                   help="A2C seeds per level, never more on replay (default: the config's 2, +1 per replay "
                        "up to 8; 1 and no more was the behaviour before)")
    args = p.parse_args()
    for cell in args.cells.split(","):
        for score in args.scores.split(","):
            measure(cell, score, args)


if __name__ == "__main__":
    main()
