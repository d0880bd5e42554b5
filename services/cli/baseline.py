"""`groove baseline`: train hand-designed agents (A2C or PPO) on one Grid-World level.

    groove baseline --algo a2c|ppo --env gridworld:NAME --seeds N [--updates U]
                    [--seed S | --layouts K] [--json FILE]

NAME is a handcrafted level (dense, sparse, long, longer, long_dense), ``random`` or
``random:SEED``. A handcrafted level's difficulty depends on where its start and
objects fall, so by default it is trained on K = 8 layout seeds (0 … K−1) and the
spread over layouts is reported; ``--seed S`` picks one layout. N agent seeds
(0 … N−1) per layout train together in one batch for U agent updates (default: the
level's lifetime, 2500 for the handcrafted levels). Prints one JSON object: per layout
every seed's final return next to the level's DP optimum and the uniform-random
policy's return, and their mean and spread.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import json

from services.runtime.errors import RuntimeFailure, UsageError, check_writable

ALGOS = ("a2c", "ppo")
_ENV_PREFIX = "gridworld:"
_CHUNKS = 50  # host-side pieces of the lifetime, so the progress bar moves


def add_parser(sub) -> None:
    p = sub.add_parser("baseline", help="train A2C or PPO agents on a Grid-World level",
                       description="Train hand-designed agents (A2C or PPO) on a Grid-World level, against its "
                       "DP optimum; a handcrafted level is trained over its layouts, with their spread.")
    p.add_argument("--algo", required=True, choices=ALGOS, help="the hand-designed update rule")
    p.add_argument("--env", required=True, metavar="gridworld:NAME", help="NAME: dense|sparse|long|longer|long_dense|random|random:SEED")
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="agent seeds trained together (default 1)")
    p.add_argument("--updates", type=int, default=None, metavar="U", help="agent updates (default: the level's lifetime)")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="one layout seed of a handcrafted level")
    p.add_argument("--layouts", type=int, default=None, metavar="K",
                   help="layout seeds 0 … K−1 of a handcrafted level (default 8; 1 for random levels)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the result to FILE")
    p.set_defaults(run=run)


def _level_name(env: str) -> str:
    if not env.startswith(_ENV_PREFIX) or env == _ENV_PREFIX:
        raise UsageError(f"bad --env {env!r}: expected gridworld:NAME")
    return env[len(_ENV_PREFIX):]


def _rule(algo: str):
    from groove_core.rules.a2c import A2C
    from groove_core.rules.ppo import PPO

    return {"a2c": A2C, "ppo": PPO}[algo]()


def _layouts(name: str, args) -> list:
    """``[(level, layout seed)]`` to train on."""
    from groove_core.envs.levels import HANDCRAFTED_SPECS
    from groove_core.evaluation.suites import HANDCRAFTED_LAYOUTS
    from services.cli.common import resolve_level

    if args.layouts is not None and args.layouts <= 0:
        raise UsageError(f"--layouts must be positive, got {args.layouts}")
    if args.layouts is not None and args.seed is not None:
        raise UsageError("--seed picks one layout; --layouts K takes seeds 0 … K−1: give one of them")
    if name not in HANDCRAFTED_SPECS:
        if args.layouts not in (None, 1):
            raise UsageError(f"--layouts applies to handcrafted levels; {name!r} is a random level")
        return [resolve_level(name, args.seed)]
    if args.seed is not None:
        return [resolve_level(name, args.seed)]
    return [resolve_level(name, i) for i in range(args.layouts or HANDCRAFTED_LAYOUTS)]


def run(args) -> int:
    # Every check a user can fail comes before any JAX work.
    name = _level_name(args.env)
    if args.seeds <= 0:
        raise UsageError(f"--seeds must be positive, got {args.seeds}")
    if args.updates is not None and args.updates <= 0:
        raise UsageError(f"--updates must be positive, got {args.updates}")
    out_path = check_writable("--json", args.json) if args.json else None
    layouts = _layouts(name, args)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from groove_core.agents.networks import make_agent
    from groove_core.envs.gridworld import GridWorld
    from groove_core.envs.levels import stack_levels
    from groove_core.envs.optimal import optimal_return
    from groove_core.evaluation.train import Trainer, train_batch_chunked
    from services.cli.common import progress_bar

    levels_list = [lv for lv, _ in layouts]
    updates = int(levels_list[0].lifetime) if args.updates is None else args.updates
    # A table covering just these levels' (cell, objects-present) states: the same agent
    # (one row per state, zero-initialised) as the padded 13×13×2⁸ table, far cheaper.
    env = GridWorld(
        "tabular",
        table_size=max(int(max(lv.height, lv.width)) for lv in levels_list),
        table_objects=max(int(lv.obj_valid.sum()) for lv in levels_list),
    )
    trainer = Trainer(env, make_agent("tabular", env), _rule(args.algo), num_updates=updates)
    n, k = args.seeds, len(layouts)
    keys = jnp.stack([jax.random.PRNGKey(i) for _ in range(k) for i in range(n)])
    levels = stack_levels([lv for lv in levels_list for _ in range(n)])
    with progress_bar(updates, f"{args.algo} on {name}") as bar:
        result = train_batch_chunked(
            trainer, keys, levels, chunk=max(1, -(-updates // _CHUNKS)), on_chunk=bar.update
        )
    final = np.asarray(result.final_return, np.float64).reshape(k, n)
    rand = np.asarray(result.random_return, np.float64).reshape(k, n)
    optimal = jax.jit(jax.vmap(optimal_return))(stack_levels(levels_list))
    per_layout = [
        {"level_seed": seed, "returns": final[j].tolist(), "mean_return": float(final[j].mean()),
         "optimal_return": float(optimal[j]), "random_policy_return": float(rand[j].mean())}
        for j, (_, seed) in enumerate(layouts)
    ]
    report = {"env": args.env, "algo": args.algo, "seeds": n, "updates": updates}
    if k == 1:
        report.update(per_layout[0])
    else:
        means = final.mean(axis=1)
        report.update({
            "layouts": per_layout,
            "mean_return": float(means.mean()),
            "layout_spread": {"std": float(means.std(ddof=1)), "min": float(means.min()), "max": float(means.max())},
            "optimal_return": float(np.mean(optimal)),
            "random_policy_return": float(rand.mean()),
        })
    text = json.dumps(report)
    if out_path is not None:
        try:
            out_path.write_text(text + "\n")
        except OSError as e:
            raise RuntimeFailure(f"could not write {args.json}: {e.strerror or e}") from None
    print(text)
    return 0
