"""Where a meta-step's time goes, and how far it is from the matmul floor; one JSON line per figure.

    python benchmarks/step_profile.py [--cell gru] [--lifetimes 16] [--envs 16] [--hidden 256]
                                      [--rounds 7] [--steps 12]

At `meta_step.py`'s configuration (uniform scoring), the parts are timed separately, in
rounds that alternate between them (so a burst of load on a shared machine falls on all),
each figure the median over rounds, in wall seconds per meta-step:

  profile_step_s            a whole `MetaTrainer.step`
  profile_advance_s         its learner phase on device: K agent updates of every lifetime
                            and the meta-gradient through them (`LearnerPhase._advance`)
  profile_advance_no_lpg_s  the same with an LPG of 8 units, whose matmuls cost nothing:
                            env steps, agent and critic updates and their backward pass
  profile_rollouts_s        of that, the K + 1 rollouts alone (env steps, behaviour policy)
  profile_lpg_fwd_s, profile_lpg_fwd_bwd_s
                            the LPG network alone on the step's shapes, K applications on
                            [T, lifetimes·envs] inputs, forward, and with the gradient in η
                            and the inputs as the meta-gradient takes it
  profile_evaluate_s        evaluation of one ended lifetime (final policy, random policy,
                            DP optimum); profile_evaluate_per_step_s amortises it over the
                            lifetimes that end per step
  profile_host_and_rest_s   step − advance − evaluation: the curriculum phase, restarts,
                            the meta-optimiser step, metrics and Python

The floor: `hlo_dot_gflop` counts the compiled advance's matmul FLOPs with every loop body
weighted by its trip count (`hlo_flops.py`; XLA's `cost_analysis`, also given, counts a
body once). `matmul_gflops` is a 2048² float32 matmul on all cores, the best this machine
does; `floor_s` = hlo_dot_gflop / matmul_gflops and `fraction_of_peak` = floor_s / step.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from env_throughput import emit  # noqa: E402
from hlo_flops import loop_weighted_dot_flops  # noqa: E402

from groove_core import lifetimes as lt  # noqa: E402
from groove_core.envs.levels import LevelDistribution  # noqa: E402
from groove_core.lpg.meta import MetaConfig  # noqa: E402
from groove_core.lpg.network import LPGInputs  # noqa: E402
from groove_core.lpg.rule import LPGRule  # noqa: E402
from groove_core.metatrain import CurriculumConfig, MetaTrainConfig, MetaTrainer  # noqa: E402
from groove_core.phases import take  # noqa: E402
from groove_core.rollout import collect  # noqa: E402


def config(args, hidden: int) -> MetaTrainConfig:
    return MetaTrainConfig(
        num_lifetimes=args.lifetimes, meta=MetaConfig(num_envs=args.envs), lpg=LPGRule(hidden=hidden, cell=args.cell),
        levels=LevelDistribution(lifetime_range=(args.lifetime, args.lifetime)),
        curriculum=CurriculumConfig(score="uniform"), track_normalized_return=False,
    )


def rollouts_fn(trainer: MetaTrainer):
    """The K + 1 rollouts of every lifetime, under its current policy."""
    env, agent, m = trainer.env, trainer.agent, trainer.cfg.meta

    def one(agents, level, key):
        policy = lambda obs: agent.apply(agents.params, obs).logits  # noqa: E731

        def body(env_state, k):
            rollout, env_state = collect(k, env, policy, env_state, level, m.rollout_len)
            return env_state, rollout.rewards.sum()

        return jax.lax.scan(body, agents.env_state, jax.random.split(key, m.num_inner_updates + 1))[1]

    return jax.jit(jax.vmap(one))


def lpg_fns(trainer: MetaTrainer, key):
    """(forward, forward + gradient) of the LPG network at the step's shapes."""
    m, net = trainer.cfg.meta, trainer.rule.network
    k, t, b = m.num_inner_updates, m.rollout_len, trainer.cfg.num_lifetimes * m.num_envs
    k1, k2, k3 = jax.random.split(key, 3)
    y = jnp.full((k, t, b, net.y_dim), 1.0 / net.y_dim)
    xs = (jax.random.normal(k1, (k, t, b)), jax.random.uniform(k2, (k, t, b)) < 0.05, jax.random.uniform(k3, (k, t, b)))

    def total(eta, rewards, pi_a):
        def body(acc, x):
            r, d, p = x
            inputs = LPGInputs(rewards=r, dones=d, gamma=jnp.float32(0.99), pi_a=p, y_t=y[0], y_tp1=y[0])
            pi_hat, y_logits = net.apply(eta, inputs, method="logits")
            return acc + jnp.sum(pi_hat) + jnp.sum(y_logits), None

        return jax.lax.scan(body, 0.0, (rewards, xs[1], pi_a))[0]

    fwd, grad = jax.jit(total), jax.jit(jax.grad(total, argnums=(0, 1, 2)))
    return (lambda eta: fwd(eta, xs[0], xs[2])), (lambda eta: grad(eta, xs[0], xs[2]))


def matmul_gflops() -> float:
    a = jnp.ones((2048, 2048), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    best = min(_time(lambda: f(a)) for _ in range(5))
    return 2 * 2048**3 / best / 1e9


def _time(fn) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cell", default="gru", choices=["gru", "lstm"])
    p.add_argument("--lifetimes", type=int, default=16)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--lifetime", type=int, default=250)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--steps", type=int, default=12, help="meta-steps per round of profile_step_s")
    args = p.parse_args()

    trainer, small = MetaTrainer(config(args, args.hidden)), MetaTrainer(config(args, 8))
    state = trainer.init()
    for _ in range(5):  # past the first endings, so every bucket is compiled
        state, _ = trainer.step(state)
    jax.block_until_ready(state.eta)
    key = jax.random.PRNGKey(1)
    rows = jnp.arange(args.lifetimes, dtype=jnp.int32)
    life, life_small = state.lifetimes, small.initial_state().lifetimes
    eta_small = small.initial_state().eta
    rollouts = rollouts_fn(trainer)
    lpg_fwd, lpg_grad = lpg_fns(trainer, key)
    one = np.zeros(1, np.int32)
    evaluate = jax.jit(trainer.learner.evaluate_rows)
    parts = {
        "advance": lambda: trainer.learner._advance(state.eta, life, key, rows),
        "advance_no_lpg": lambda: small.learner._advance(eta_small, life_small, key, rows),
        "rollouts": lambda: rollouts(life.agents, life.levels, lt.row_keys(key, rows)),
        "lpg_fwd": lambda: lpg_fwd(state.eta),
        "lpg_fwd_bwd": lambda: lpg_grad(state.eta),
        "evaluate": lambda: evaluate(key, jnp.asarray(one), take(life.agents.params, one), take(life.levels, one)),
    }
    for fn in parts.values():
        jax.block_until_ready(fn())
    times = {name: [] for name in [*parts, "step"]}
    ended = 0
    for _ in range(args.rounds):
        for name, fn in parts.items():
            times[name].append(_time(fn))
        t = time.perf_counter()
        for _ in range(args.steps):
            state, out = trainer.step(state)
            ended += out["lifetime/ended"]
        jax.block_until_ready(state.eta)
        times["step"].append((time.perf_counter() - t) / args.steps)
    med = {name: statistics.median(v) for name, v in times.items()}
    per_step_ended = ended / (args.rounds * args.steps)

    compiled = trainer.learner._advance.lower(state.eta, life, key, rows).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    dot_gflop = loop_weighted_dot_flops(compiled.as_text()) / 1e9
    peak = matmul_gflops()

    conf = dict(cell=args.cell, lifetimes=args.lifetimes, envs=args.envs, lifetime=args.lifetime, hidden=args.hidden,
                rounds=args.rounds, fast=getattr(trainer.rule.network, "fast", False))
    for name in ("step", "advance", "advance_no_lpg", "rollouts", "lpg_fwd", "lpg_fwd_bwd", "evaluate"):
        emit(f"profile_{name}_s", med[name], "s", **conf)
    emit("profile_evaluate_per_step_s", med["evaluate"] * per_step_ended, "s", ended_per_step=per_step_ended, **conf)
    emit("profile_host_and_rest_s", med["step"] - med["advance"] - med["evaluate"] * per_step_ended, "s", **conf)
    emit("hlo_dot_gflop", dot_gflop, "GFLOP", **conf)
    emit("xla_cost_gflop_body_once", (cost or {}).get("flops", float("nan")) / 1e9, "GFLOP", **conf)
    emit("matmul_gflops", peak, "GFLOP/s", **conf)
    emit("floor_s", dot_gflop / peak, "s", **conf)
    emit("fraction_of_peak", dot_gflop / peak / med["step"], "", **conf)


if __name__ == "__main__":
    main()
