"""The measurements behind three curriculum defaults:
the rank temperature β, the number of antagonist seeds, and whether the meta-gradient
follows θ into the LPG network's inputs.

Short meta-training runs of the `cpu` preset in the single-process loop, one per arm:

  new         the defaults (2 antagonist seeds, +1 per replay up to 8; inputs on)
  one_seed    the old antagonist: 1 seed, never more
  no_inputs   ``lpg.meta_grad_through_inputs = False`` (the public code's setting)

Each writes ``<out>/<arm>/metrics.jsonl`` (every meta-step), its η at the validation
steps and its final buffer and antagonist cache, and is skipped when ``done.json`` is
there, so the command is resumable. Then:

  temperature     on the ``new`` run's final buffer: the replay distribution's effective
                  number of levels 1/Σp², its top level's share and its number of
                  candidates, for β in {0.1, 0.3, 1, 3}; and the logged per-step
                  ``buffer/replay_effective_levels`` of the run (β = 0.1).
  winners_curse   for the 20 top-ranked stored levels of ``new`` and ``one_seed``: their
                  cached A2C return against a fresh 8-seed estimate (other keys).
  inputs          ``new`` against ``no_inputs``: the 5 largest meta-gradient norms and
                  the validation IQM (32 validation levels of the training distribution,
                  2 agent seeds each, the preset's 150-update validation budget; A2C with
                  2 seeds normalises) at the same steps.

    python experiments/curriculum_checks.py --out docs/results/curriculum_checks --steps 400
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import pickle
import time

import jax
import jax.numpy as jnp
import numpy as np

ARMS = {
    "new": [],
    "one_seed": ["antagonist.seeds=1", "antagonist.max_seeds=1"],
    "no_inputs": ["lpg.meta_grad_through_inputs=false"],
}
TEMPERATURES = (0.1, 0.3, 1.0, 3.0)


def job_for(arm: str, steps: int):
    from services.config import job as config

    return config.resolve("cpu", overrides=[*ARMS[arm], f"max_steps={steps}"])


def run_arm(arm: str, out: pathlib.Path, steps: int, validate_every: int) -> None:
    """The arm's meta-training run, resumable at the level of whole runs."""
    from groove_core.metatrain import MetaTrainer

    d = out / arm
    if (d / "done.json").exists() and (d / "final.pkl").exists():  # the pickles are not committed
        return
    d.mkdir(parents=True, exist_ok=True)
    trainer = MetaTrainer(job_for(arm, steps).global_core())
    state = trainer.init()
    etas = {0: jax.device_get(state.eta)}
    t0 = time.time()
    with open(d / "metrics.jsonl", "w") as log:
        while int(state.step) < steps:
            state, m = trainer.step(state)
            step = int(state.step)
            log.write(json.dumps({"step": step, "wall_s": time.time() - t0, **m}) + "\n")
            if step % validate_every == 0:
                etas[step] = jax.device_get(state.eta)
    with open(d / "final.pkl", "wb") as f:
        pickle.dump(jax.device_get({"etas": etas, "buffer": state.buffer, "cache": state.cache}), f)
    (d / "done.json").write_text(json.dumps({"train_s": time.time() - t0, "steps": steps}))


def load(out: pathlib.Path, arm: str) -> dict:
    with open(out / arm / "final.pkl", "rb") as f:
        return pickle.load(f)


def metrics(out: pathlib.Path, arm: str) -> list[dict]:
    return [json.loads(line) for line in (out / arm / "metrics.jsonl").read_text().splitlines()]


def temperature(out: pathlib.Path, steps: int) -> dict:
    from groove_core.curriculum.plr import LevelSampler

    buffer = load(out, "new")["buffer"]
    job = job_for("new", steps)
    rows = {}
    for beta in TEMPERATURES:
        cur = job.curriculum
        sampler = LevelSampler(capacity=cur.capacity, replay_prob=cur.replay_prob, temperature=beta,
                               staleness_coef=cur.staleness_coef)
        # As a hand-out sees it mid-run: the rows' levels are in flight.
        p = np.asarray(sampler.replay_distribution(jax.tree.map(jnp.asarray, buffer)))
        rows[str(beta)] = {"effective_levels": float(1 / np.sum(p**2)), "top_share": float(p.max()),
                           "candidates": int((p > 0).sum())}
    logged = [m["buffer/replay_effective_levels"] for m in metrics(out, "new") if "buffer/replay_effective_levels" in m]
    return {"by_temperature": rows, "stored": int(np.asarray(buffer.filled).sum()),
            "run_beta_0.1_logged_effective_levels": {"median": float(np.median(logged)), "max": float(np.max(logged)),
                                                     "last_100_mean": float(np.mean(logged[-100:]))}}


def winners_curse(out: pathlib.Path, steps: int, top: int = 20, fresh_seeds: int = 8) -> dict:
    from groove_core.curriculum import antagonist_cache
    from groove_core.metatrain import MetaTrainer

    res = {}
    for arm in ("new", "one_seed"):
        data = load(out, arm)
        buffer, cache = data["buffer"], data["cache"]
        filled = np.asarray(buffer.filled)
        order = np.argsort(-np.where(filled, np.asarray(buffer.scores), -np.inf))[: min(top, int(filled.sum()))]
        ids = np.asarray(buffer.ids)[order]
        cached, count = (np.asarray(x) for x in antagonist_cache.lookup(jax.tree.map(jnp.asarray, cache), ids))
        trainer = MetaTrainer(job_for("new", steps).global_core())
        levels = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[order]), buffer.levels)
        rets = trainer.curriculum.antagonist_returns(jax.random.PRNGKey(0xC0FFEE), levels, np.full(ids.size, fresh_seeds))
        fresh = rets.reshape(ids.size, fresh_seeds).mean(axis=1)
        gap = cached - fresh
        res[arm] = {"levels": int(ids.size), "mean_cached_seeds": float(count.mean()),
                    "cached_minus_fresh_mean": float(gap.mean()),
                    "cached_minus_fresh_se": float(gap.std(ddof=1) / np.sqrt(gap.size)),
                    "abs_gap_mean": float(np.abs(gap).mean())}
    return res


def validation_iqm(job, eta, levels: int = 32) -> dict:
    from groove_core.evaluation import stats, suites

    rule = suites.rule_for("gridworld", job.lpg)
    a2c = suites.baseline_rule("gridworld")
    scores = []
    for i in range(levels):
        name = suites.validation_name(i)
        # The in-run validation's budget (the cpu preset's metatest_updates): one compile.
        budget = suites.Budget(updates=job.metatest_updates, num_envs=job.meta.num_envs,
                               eval_episodes=job.eval_episodes)
        mine = suites.train_env("gridworld", name, (0, 1), rule, eta, budget, level_dist=job.levels)
        base = suites.train_env("gridworld", name, (0, 1), a2c, None, budget, suites.ROLE_BASELINE, level_dist=job.levels)
        b = suites.Baseline(a2c_return=float(base.returns.mean()), random_return=float(base.random_returns.mean()))
        scores.append(suites.normalize("gridworld", name, mine.returns, b))
    matrix = np.stack(scores, axis=1)
    agg = stats.aggregate(matrix, reps=1000)
    return {"iqm": agg["iqm"], "iqm_ci": list(agg["iqm_ci"]), "tasks": int(agg["num_tasks"])}


def inputs_ablation(out: pathlib.Path, steps: int) -> dict:
    res = {}
    for arm in ("new", "no_inputs"):
        job = job_for(arm, steps)
        norms = sorted((m["meta/grad_norm"] for m in metrics(out, arm)), reverse=True)
        etas = load(out, arm)["etas"]
        res[arm] = {"meta_grad_through_inputs": job.lpg.meta_grad_through_inputs, "top5_grad_norms": norms[:5],
                    "validation": {str(s): validation_iqm(job, e) for s, e in sorted(etas.items())}}
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--validate-every", type=int, default=200)
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    from services.runtime import paths

    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(paths.groove_home() / "jax_cache"))  # groove's own
    for arm in ARMS:
        run_arm(arm, out, args.steps, args.validate_every)
        print(json.dumps({"arm": arm, **json.loads((out / arm / "done.json").read_text())}), flush=True)
    report = {"steps": args.steps, "machine": f"{os.cpu_count()} CPU cores, jax {jax.__version__} {jax.default_backend()}",
              "temperature": temperature(out, args.steps)}
    print(json.dumps({"temperature": report["temperature"]}), flush=True)
    report["winners_curse"] = winners_curse(out, args.steps)
    print(json.dumps({"winners_curse": report["winners_curse"]}), flush=True)
    report["inputs"] = inputs_ablation(out, args.steps)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({"inputs": report["inputs"]}), flush=True)


if __name__ == "__main__":
    main()
