"""XLA's compiled memory analysis of the LPG meta-gradient, at the paper's shapes.

Lowers `batched_meta_gradient` on abstract inputs (`jax.eval_shape`: no arrays are
allocated), compiles it for the default backend and prints one JSON line per
configuration with XLA's buffer sizes: arguments (η, the lifetimes' agent states,
levels, keys), outputs (mean gradient, new states, metrics) and temporaries (the
residuals the backward pass keeps, the largest memory term). The live peak is about
argument + output + temp − alias.

Per lifetime a tabular Grid-World agent holds 169 cells × 256 object masks = 43,264
states × (5 policy + 8 y + 1 value) float32 = 2.4 MB, so 512 lifetimes' θ alone are
1.2 GB and one copy per inner update (what a plain backward keeps) is 6 GB; lifetime
chunks (``lifetime_minibatch``) and remat bound what is live at once.

    python benchmarks/meta_memory.py                 # paper shapes and the small CPU preset
    python benchmarks/meta_memory.py --preset small  # just the small one
    python benchmarks/meta_memory.py --run small:all:noremat  # execute and time one variant
    python benchmarks/meta_memory.py --preset paper --table preset  # the paper preset's own table

``--table preset`` sizes the tabular table to the groove preset's level distribution
(`gridworld_for`: the paper preset's 10×10 grids with up to 5 objects make 100 × 2⁵ =
3,200 states instead of 43,264) and draws the levels from it; that is what `groove
train --preset paper` runs.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.envs.levels import gridworld_for, sample_level
from groove_core.lpg import meta
from groove_core.lpg.network import init_lpg
from groove_core.lpg.rule import LPGRule

GIB = 1 << 30

# name: (lifetimes, MetaConfig fields, LPGRule fields)
PRESETS = {
    "paper": (512, dict(num_inner_updates=5, rollout_len=20, num_envs=64), dict(hidden=256, cell="lstm")),
    # The shapes measured on the 2-core CPU in REFERENCE.md (GRU 256 like the public code).
    "small": (16, dict(num_inner_updates=5, rollout_len=20, num_envs=16), dict(hidden=256, cell="gru")),
}
# The groove preset whose level distribution sizes the table under ``--table preset``.
TABLE_PRESET = {"paper": "paper", "tiny": "smoke"}
PRESETS["tiny"] = (4, dict(num_inner_updates=2, rollout_len=10, num_envs=8), dict(hidden=16, cell="lstm"))
VARIANTS = {
    "tiny": [(None, False), (2, True)],
    "paper": [(None, False), (None, True), (128, True), (32, True), (32, False)],
    "small": [(None, False), (None, True), (4, True)],
}


def _inputs(num, env, agent, rule, cfg, key, dist=None):
    """(eta, states, levels, keys) for ``num`` lifetimes; call under `jax.eval_shape` for shapes."""
    k_eta, k_lv, k_st, k_run = jax.random.split(key, 4)
    eta = init_lpg(k_eta, rule)
    draw = sample_level if dist is None else (lambda k: sample_level(k, dist))
    levels = jax.vmap(draw)(jax.random.split(k_lv, num))
    states = jax.vmap(lambda k, lv: meta.init_agent_state(k, env, agent, rule, lv, cfg))(
        jax.random.split(k_st, num), levels
    )
    return eta, states, levels, jax.random.split(k_run, num)


def _nbytes(tree) -> int:
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def table_env(preset: str, table: str):
    """``(env, level distribution or None)``: the padded 13×13×2⁸ table, or the one sized to
    the groove preset's level distribution."""
    if table == "padded":
        return GridWorld(), None
    if preset not in TABLE_PRESET:
        raise SystemExit(f"--table preset: {preset!r} has no groove preset (choose from {', '.join(TABLE_PRESET)})")
    from services.config import job as config  # the preset's level distribution (yaml only: no Ray or MLflow)

    dist = config.resolve(TABLE_PRESET[preset]).levels
    return gridworld_for(dist), dist


def analyse(preset: str, minibatch: int | None, remat: bool, run: bool = False, table: str = "padded") -> dict:
    num, meta_fields, rule_fields = PRESETS[preset]
    env, dist = table_env(preset, table)
    agent = make_agent("tabular", env)
    rule = LPGRule(**rule_fields)
    cfg = meta.MetaConfig(**meta_fields, lifetime_minibatch=minibatch, remat=remat)
    abstract = jax.eval_shape(lambda k: _inputs(num, env, agent, rule, cfg, k, dist), jax.random.PRNGKey(0))
    fn = jax.jit(meta.batched_meta_gradient, static_argnums=(4, 5, 6, 7))
    t0 = time.perf_counter()
    compiled = fn.lower(*abstract, env, agent, rule, cfg).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    peak = mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes - mem.alias_size_in_bytes
    row = {
        "bench": "meta_memory",
        "backend": jax.default_backend(),
        "preset": preset,
        "lifetimes": num,
        "envs": cfg.num_envs,
        "K": cfg.num_inner_updates,
        "T": cfg.rollout_len,
        "cell": f"{rule.cell}{rule.hidden}",
        "lifetime_minibatch": minibatch or num,
        "remat": remat,
        "table": f"{env.table_size}x{env.table_size}x2^{env.table_objects}",
        "eta_params": sum(x.size for x in jax.tree.leaves(abstract[0])),
        "agent_params_per_lifetime": sum(x.size for x in jax.tree.leaves(abstract[1].params)) // num,
        "agent_states_gib": round(_nbytes(abstract[1]) / GIB, 3),
        "argument_gib": round(mem.argument_size_in_bytes / GIB, 3),
        "output_gib": round(mem.output_size_in_bytes / GIB, 3),
        "temp_gib": round(mem.temp_size_in_bytes / GIB, 3),
        "alias_gib": round(mem.alias_size_in_bytes / GIB, 3),
        "peak_estimate_gib": round(peak / GIB, 3),
        "fits_80gb": peak < 80e9,
        "compile_s": round(compile_s, 1),
    }
    if run:
        concrete = jax.jit(lambda k: _inputs(num, env, agent, rule, cfg, k, dist))(jax.random.PRNGKey(0))
        jax.block_until_ready(compiled(*concrete))  # warm-up
        t0 = time.perf_counter()
        steps = 3
        for _ in range(steps):
            grad, states, _ = compiled(concrete[0], *concrete[1:])
            concrete = (concrete[0], states) + concrete[2:]
        jax.block_until_ready(grad)
        row["meta_step_s"] = round((time.perf_counter() - t0) / steps, 3)
        row["env_steps_per_s"] = round(num * cfg.num_envs * cfg.rollout_len * (cfg.num_inner_updates + 1) / row["meta_step_s"])
        stats = jax.devices()[0].memory_stats() or {}
        if "peak_bytes_in_use" in stats:
            row["device_peak_gib"] = round(stats["peak_bytes_in_use"] / GIB, 3)
    return row


def _parse_run(spec: str):
    preset, minibatch, remat = spec.split(":")
    return preset, (None if minibatch in ("", "all") else int(minibatch)), remat == "remat"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=[*PRESETS, "all"], default=None,
                    help="variants to analyse (default: all, or none when --run is given)")
    ap.add_argument("--table", choices=["padded", "preset"], default="padded",
                    help="the padded 13x13x2^8 table, or the one sized to the groove preset's levels")
    ap.add_argument("--variant", action="append", default=[], metavar="MINIBATCH:remat|noremat",
                    help="analyse only these variants of --preset (default: its list)")
    ap.add_argument("--run", action="append", default=[], metavar="PRESET:MINIBATCH:remat|noremat",
                    help="also execute this variant on real arrays and time a meta-step")
    args = ap.parse_args()
    preset = args.preset or ("all" if not args.run else None)
    presets = list(PRESETS) if preset == "all" else [preset] if preset else []
    for preset in presets:
        variants = [_parse_run(f"{preset}:{v}")[1:] for v in args.variant] or VARIANTS[preset]
        for minibatch, remat in variants:
            print(json.dumps(analyse(preset, minibatch, remat, table=args.table)), flush=True)
    for spec in args.run:
        print(json.dumps(analyse(*_parse_run(spec), run=True, table=args.table)), flush=True)


if __name__ == "__main__":
    main()
