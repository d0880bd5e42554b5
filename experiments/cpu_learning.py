"""Does meta-training learn on a CPU? The evidence run for the meta-learning core.

Meta-trains η with the single-process loop for a wall-clock budget, logging every
meta-step to ``<out>/metrics.jsonl`` and saving η snapshots, then meta-tests the untrained
η (the same initialisation) and the trained η on a fixed, seeded set of held-out random
levels: fresh tabular agents trained for each level's lifetime, several agent seeds,
A2C-normalised returns with 95 % stratified-bootstrap CIs.

    python experiments/cpu_learning.py --score algorithmic_regret --minutes 25 --out out/ar
    python experiments/cpu_learning.py --score uniform --minutes 25 --out out/uniform
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import pickle
import time

import jax
import numpy as np

from groove_core.evaluation import heldout
from groove_core.metatrain import MetaTrainConfig, MetaTrainer
from services.config import job as job_config


def cpu_config(score: str, seed: int) -> MetaTrainConfig:
    """The `cpu` preset of `groove train`, with the curriculum's score and the seed set."""
    job = job_config.resolve("cpu", overrides=[f"curriculum.score={score}", f"seed={seed}"])
    return job.core()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--score", default="algorithmic_regret")
    p.add_argument("--minutes", type=float, default=25.0)
    p.add_argument("--max-steps", type=int, default=100000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heldout-levels", type=int, default=32)
    p.add_argument("--agent-seeds", type=int, default=4)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = cpu_config(args.score, args.seed)
    trainer = MetaTrainer(cfg)
    state = trainer.init()
    eta0 = state.eta
    start = time.time()
    with open(out / "metrics.jsonl", "w") as log:
        while time.time() - start < args.minutes * 60 and int(state.step) < args.max_steps:
            state, metrics = trainer.step(state)
            metrics.update(step=int(state.step), wall_s=time.time() - start)
            log.write(json.dumps(metrics) + "\n")
            log.flush()
            if int(state.step) % 100 == 0:
                with open(out / f"eta_{int(state.step):06d}.pkl", "wb") as f:
                    pickle.dump(jax.device_get(state.eta), f)
    train_s = time.time() - start
    with open(out / "eta_final.pkl", "wb") as f:
        pickle.dump(jax.device_get(state.eta), f)

    levels = heldout.heldout_levels(args.heldout_levels, seed=1, dist=cfg.levels)
    max_updates = trainer.max_lifetime
    kw = dict(env=trainer.env, num_envs=cfg.meta.num_envs)
    t = time.time()
    untrained = heldout.evaluate(cfg.lpg, eta0, levels, args.agent_seeds, seed=7, max_updates=max_updates, **kw)
    trained = heldout.evaluate(cfg.lpg, state.eta, levels, args.agent_seeds, seed=7, max_updates=max_updates,
                               a2c_returns=untrained["a2c_returns"], **kw)
    eval_s = time.time() - t
    summary = {
        "score": args.score,
        "config": dataclasses.asdict(cfg),
        "meta_steps": int(state.step),
        "train_seconds": train_s,
        "eval_seconds": eval_s,
        "lifetimes_ended": int(state.lifetimes_ended),
        "skipped_steps": int(state.skipped_steps),
        "heldout": {"levels": args.heldout_levels, "agent_seeds": args.agent_seeds, "level_seed": 1},
        "a2c_beats_random_levels": int(untrained["a2c_beats_random"].sum()),
        "untrained": untrained["aggregate"],
        "trained": trained["aggregate"],
        "untrained_mean_return": float(untrained["returns"].mean()),
        "trained_mean_return": float(trained["returns"].mean()),
        "a2c_mean_return": float(untrained["a2c_returns"].mean()),
        "random_mean_return": float(untrained["random_returns"].mean()),
        "machine": f"{os.cpu_count()} CPU cores, jax {jax.__version__} {jax.default_backend()}",
    }
    np.savez(out / "heldout.npz", **{f"untrained_{k}": v for k, v in untrained.items() if k != "aggregate"},
             **{f"trained_{k}": v for k, v in trained.items() if k != "aggregate"})
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps({k: summary[k] for k in ("score", "meta_steps", "untrained", "trained")}, default=str))


if __name__ == "__main__":
    main()
