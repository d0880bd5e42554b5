"""What PVL and L1's value pass costs a meta-step; one JSON line per figure.

    python benchmarks/value_pass_cost.py [--preset cpu] [--rounds 40]

PLR scores a level by its episodes over the meta-step's K + 1 rollouts, each under the value
head it was collected with (`lpg.meta._advantages`). For the K inner rollouts that is a pass
of the agent on the rollout and a GAE scan beside the rule's update, which computes its own
values. Whether XLA merges that pass with the update's is what this measures: the learner
advance (`LearnerPhase._advance`, the K updates of every lifetime and the meta-gradient) is
compiled twice, as written and with `_advantages` replaced by zeros of its shape, and the
two are timed in alternating rounds, so a burst of load on a shared machine falls on both.

Figures, per variant (`with_value_pass`, `without`):
  value_pass_advance_cpu_s   median process CPU seconds (all threads) of one advance: on a
                             loaded machine it moves less than wall time does
  value_pass_advance_wall_s  median wall seconds of the same calls
  value_pass_dot_gflop       the compiled advance's matmul GFLOP, loop bodies weighted by
                             their trip counts (`hlo_flops.py`)
and `value_pass_cpu_overhead`, the ratio of the two CPU medians minus one.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from env_throughput import emit  # noqa: E402
from hlo_flops import loop_weighted_dot_flops  # noqa: E402

from groove_core.lpg import meta  # noqa: E402
from groove_core.metatrain import trainer_for  # noqa: E402
from services.config import job as config  # noqa: E402


def _zeros(agent, params, rollout, cfg):
    return jnp.zeros_like(rollout.rewards)


def compiled_advance(core, advantages):
    """The advance of a fresh trainer, traced while `meta._advantages` is ``advantages``."""
    real = meta._advantages
    meta._advantages = advantages
    try:
        trainer = trainer_for(core)
        state = trainer.init()
        args = (state.eta, state.lifetimes, jax.random.PRNGKey(1), jnp.arange(core.num_lifetimes, dtype=jnp.int32))
        compiled = trainer.learner._advance.lower(*args).compile()
    finally:
        meta._advantages = real
    return (lambda: compiled(*args)), compiled.as_text()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--rounds", type=int, default=40)
    args = p.parse_args()
    core = config.resolve(args.preset).global_core()
    variants = {"with_value_pass": compiled_advance(core, meta._advantages), "without": compiled_advance(core, _zeros)}
    cpu, wall = ({v: [] for v in variants} for _ in range(2))
    for fn, _ in variants.values():
        jax.block_until_ready(fn())
    for _ in range(args.rounds):
        for name, (fn, _) in variants.items():
            c, w = time.process_time(), time.perf_counter()
            jax.block_until_ready(fn())
            cpu[name].append(time.process_time() - c)
            wall[name].append(time.perf_counter() - w)
    conf = dict(preset=args.preset, rounds=args.rounds, lifetimes=core.num_lifetimes, envs=core.meta.num_envs,
                inner_updates=core.meta.num_inner_updates, rollout_len=core.meta.rollout_len)
    for name, (_, text) in variants.items():
        emit("value_pass_advance_cpu_s", statistics.median(cpu[name]), "s", variant=name, **conf)
        emit("value_pass_advance_wall_s", statistics.median(wall[name]), "s", variant=name, **conf)
        emit("value_pass_dot_gflop", loop_weighted_dot_flops(text) / 1e9, "GFLOP", variant=name, **conf)
    overhead = statistics.median(cpu["with_value_pass"]) / statistics.median(cpu["without"]) - 1
    emit("value_pass_cpu_overhead", overhead, "", **conf)


if __name__ == "__main__":
    main()
