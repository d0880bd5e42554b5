"""Is the DP optimum V* an upper bound of what the evaluation measures? One JSON line per level.

    python benchmarks/yardstick.py [--levels NAME ... | --levels all] [--repeats 64]
                                   [--episodes 4096] [--seed 0] [--a2c NAME ...] [--a2c-episodes 256]

For each Grid-World level (default: every level of the committed scoring results of
docs/results/groove_vs_lpg/confirm/runs/groove-3 where A2C's or an agent's return exceeds V*;
``all``: every level of those results):

  optimal          V* (`suites.optimal_return`, the figure the scores are normalised by).
  eval_mean/_se    the DP's greedy policy through `evaluate_returns` itself (the evaluation's
                   code path and episode accounting: the first episode of each env, a fixed
                   step budget), ``repeats`` independent 64-episode evaluations; the SE is
                   the spread of the repeats' means over sqrt(repeats).
  eval64_sd        the standard deviation of one 64-episode evaluation of that policy.
  plain_mean/_se   the greedy policy in ``episodes`` plain independent episodes (`step_env`,
                   no auto-reset, each run until it ends).
  episode_sd       the standard deviation of one episode's return (plain episodes).
  z                (plain_mean - V*) / plain_se, and eval_z for the evaluation's path.
  a2c_committed    A2C's return in the committed results (mean of 2 seeds × 64 episodes),
                   with a2c_excess_sd: its excess over V* in units of the SD of a 128-episode
                   mean of the greedy policy.

With ``--a2c`` the named levels' A2C baselines are trained again exactly as the scoring
trains them (`suites.train_env`'s trainer, the baseline's keys, 32 envs, the level's
lifetime), their 64-episode returns printed next to the committed ones, and each final
policy evaluated again in 16 blocks of ``a2c_episodes`` episodes per seed (a2c_long_mean ±
a2c_long_se). CPU-heavy: about a minute per maze level.

A summary line (``"figure": "summary"``) lists the levels whose greedy rollout differs from
V* by more than 4 SE and gives the noise of optimal-normalised scores (`episode_noise`): the
normalised per-episode SD, and the simulated noise SD of a run's IQM at 64, 256 and 1024
evaluation episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import MAX_SIZE, NUM_ACTIONS, GridWorld, mask_index, num_objects, reset, step_env
from groove_core.envs.levels import LevelDistribution
from groove_core.envs.optimal import greedy_action, optimal_q_values
from groove_core.evaluation import suites
from groove_core.evaluation.returns import agent_policy, evaluate_returns
from groove_core.evaluation.train import Trainer
from groove_core.rules.a2c import A2C

RESULTS = Path(__file__).resolve().parent.parent / "docs/results/groove_vs_lpg/confirm/runs/groove-3"
RESULT_FILES = ("mazes64.best.json", "heldout.best.json")
EVAL_EPISODES = 64  # the evaluation's episodes per figure
BASELINE_SEEDS = 2  # A2C seeds behind each committed a2c_return
BASELINE_ENVS = 32  # parallel envs of the committed A2C baselines


def run_levels() -> LevelDistribution:
    """The level distribution of the scored run (its held-out set is drawn from it)."""
    levels = json.loads((RESULTS / "trained.json").read_text())["config"]["levels"]
    return LevelDistribution(**{k: tuple(v) if isinstance(v, list) else v for k, v in levels.items()})


def committed() -> dict[str, dict]:
    """{level: its entry in the committed results} for every result file present."""
    out = {}
    for name in RESULT_FILES:
        path = RESULTS / name
        if path.exists():
            out.update(json.loads(path.read_text())["envs"])
    return out


def above_optimum(entries: dict[str, dict]) -> list[str]:
    """Levels whose committed A2C or agent return exceeds V*."""
    return [k for k, v in entries.items() if v.get("optimal_return") is not None
            and max([v["a2c_return"], *v["returns"]]) > v["optimal_return"]]


@dataclasses.dataclass(frozen=True)
class ClockedGridWorld(GridWorld):
    """The same Grid-World, observed as (steps taken, cell, mask) packed in one integer, so a
    time-dependent policy (the DP's) can act through `evaluate_returns` unchanged."""

    def observe(self, state, params):
        masks = 1 << self.table_objects
        return (state.t * (self.table_size * MAX_SIZE) + state.cell) * masks + mask_index(state.present)


def greedy_policy(env: ClockedGridWorld, q, level):
    """Logits that put all mass on the DP's greedy action, from packed observations."""
    masks, cells = 1 << env.table_objects, env.table_size * MAX_SIZE

    def logits(obs):
        t, rest = obs // (cells * masks), obs % (cells * masks)
        steps_left = level.max_steps - t
        a = jnp.argmax(q[steps_left - 1, rest // masks, rest % masks], axis=-1)
        return jnp.where(jnp.arange(NUM_ACTIONS) == a[:, None], 0.0, -1e9)

    return logits


def plain_returns(key, q, level, horizon: int, episodes: int):
    """Returns of ``episodes`` independent episodes of the greedy policy, no auto-reset."""

    def one(key):
        state = reset(key, level)

        def body(carry, k):
            state, total, alive = carry
            action = greedy_action(q, state, level)
            nxt, reward, terminated, truncated = step_env(k, state, action, level)
            total = total + jnp.where(alive, reward, 0.0)
            return (nxt, total, alive & ~(terminated | truncated)), None

        (_, total, alive), _ = jax.lax.scan(body, (state, jnp.float32(0.0), jnp.bool_(True)),
                                            jax.random.split(key, horizon))
        return total, alive

    return jax.vmap(one)(jax.random.split(key, episodes))


def check_level(name: str, repeats: int, episodes: int, entry: dict | None, dist: LevelDistribution,
                seed: int = 0) -> dict:
    level = suites.gridworld_level(name, dist)
    base = suites.gridworld_env(name, dist)
    # The smallest tables the level fits, in few distinct shapes (each shape compiles once).
    table_objects = min(base.table_objects, max(3, int(num_objects(level))))
    env = ClockedGridWorld(table_size=base.table_size, table_objects=table_objects)
    steps = int(level.max_steps)
    horizon = 250 if steps <= 250 else 750 if steps <= 750 else steps
    v_star = suites.optimal_return(name, dist)
    q = jax.jit(optimal_q_values, static_argnums=(1, 2, 3))(level, horizon, env.table_size, env.table_objects)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), suites._tag(name))
    k_eval, k_plain = jax.random.split(key)
    policy = greedy_policy(env, q, level)
    evals = jax.jit(jax.vmap(lambda k: evaluate_returns(k, env, policy, level, EVAL_EPISODES)))(
        jax.random.split(k_eval, repeats))
    evals = np.asarray(evals, np.float64)
    totals, alive = jax.jit(plain_returns, static_argnums=(3, 4))(k_plain, q, level, horizon, episodes)
    totals = np.asarray(totals, np.float64)
    assert not np.any(np.asarray(alive)), "an episode outlived max_steps"
    plain_se = totals.std(ddof=1) / math.sqrt(episodes)
    eval_se = evals.std(ddof=1) / math.sqrt(repeats)
    row = {
        "figure": "level", "level": name, "max_steps": int(level.max_steps), "optimal": v_star,
        "eval_mean": float(evals.mean()), "eval_se": float(eval_se), "eval_episodes": repeats * EVAL_EPISODES,
        "eval64_sd": float(evals.std(ddof=1)), "eval_z": float((evals.mean() - v_star) / eval_se),
        "plain_mean": float(totals.mean()), "plain_se": float(plain_se), "plain_episodes": episodes,
        "episode_sd": float(totals.std(ddof=1)), "z": float((totals.mean() - v_star) / plain_se),
    }
    if entry is not None:
        sd128 = totals.std(ddof=1) / math.sqrt(BASELINE_SEEDS * EVAL_EPISODES)
        row.update(a2c_committed=entry["a2c_return"], random_committed=entry["random_return"],
                   agent_committed=entry["returns"],
                   a2c_excess_sd=float((entry["a2c_return"] - v_star) / sd128))
    return row


def retrain_a2c(name: str, long_episodes: int, dist: LevelDistribution) -> dict:
    """The committed A2C baseline of ``name`` trained again, then evaluated at length."""
    env, level = suites.env_and_params("gridworld", name, dist)
    updates = suites.default_updates("gridworld", name, dist)
    level = level.replace(lifetime=jnp.int32(updates))
    agent = make_agent("tabular", env)
    trainer = Trainer(env, agent, A2C(), num_updates=updates, num_envs=BASELINE_ENVS,
                      num_eval_episodes=EVAL_EPISODES, num_curve_points=min(suites.CURVE_POINTS, updates),
                      respect_lifetime=True)
    keys = jnp.stack([suites.seed_key("gridworld", name, s, suites.ROLE_BASELINE) for s in range(BASELINE_SEEDS)])
    init, advance, finish = suites._jitted(trainer)
    state = advance(init(keys, level), level, None, jnp.int32(updates))
    short = np.asarray(finish(state, level).final_return, np.float64)

    def long_eval(params, k):
        return evaluate_returns(k, env, agent_policy(agent, params), level, long_episodes)

    ks = jax.random.split(jax.random.PRNGKey(suites._tag(name) + 1), BASELINE_SEEDS)
    # SE of a long evaluation from 16 independent blocks of it.
    blocks = jax.jit(jax.vmap(jax.vmap(long_eval, in_axes=(None, 0)), in_axes=(0, 0)))(
        state.agent_params, jax.vmap(lambda k: jax.random.split(k, 16))(ks))
    blocks = np.asarray(blocks, np.float64)  # [seeds, 16], each block long_episodes episodes
    per_seed = blocks.mean(axis=1)
    se = np.sqrt(np.sum(blocks.var(axis=1, ddof=1) / 16)) / BASELINE_SEEDS
    return {"a2c_rerun_64": float(short.mean()), "a2c_rerun_64_seeds": short.tolist(),
            "a2c_long_mean": float(per_seed.mean()), "a2c_long_se": float(se),
            "a2c_long_episodes": 16 * long_episodes * BASELINE_SEEDS,
            "a2c_long_seeds": per_seed.tolist()}


def iqm(x: np.ndarray) -> float:
    """Mean of the middle half (`run_stats.iqm`'s cut)."""
    lo = int(0.25 * x.size)
    return float(np.mean(np.sort(x)[lo: x.size - lo]))


def episode_noise(rows: list[dict], entries: dict[str, dict], effect: float = 0.05) -> dict:
    """How evaluation episodes bound the noise of optimal-normalised scores.

    A normalised episode's SD on a level is episode_sd / (V* − R_random), episode_sd the
    greedy policy's (a stand-in for a trained agent's). A run's score on a level is the mean
    over its 2 seeds of n-episode means, so its noise SD is that over sqrt(2 n). The per-run
    IQM's noise is simulated: the committed run's per-level scores plus that noise, 4000 times.
    """
    sds = {r["level"]: r["episode_sd"] / (r["optimal"] - r["random_committed"]) for r in rows
           if "random_committed" in r and r["optimal"] - r["random_committed"] > 1e-3}
    if not sds:
        return {}
    med = float(np.median(list(sds.values())))
    out = {"normalised_episode_sd_median": med,
           "normalised_episode_sd_max": float(max(sds.values())),
           # one run's level score (2 seeds × n episodes) within effect / 2 at one SE
           "episodes_for_level_se_below_half_effect": math.ceil((2 * med / effect) ** 2 / 2)}
    rng = np.random.default_rng(0)
    for prefix in ("maze_g1_", "heldout_"):
        names = [k for k in sds if k.startswith(prefix) and "normalized_optimal" in entries.get(k, {})]
        if not names:
            continue
        base = np.array([np.mean(entries[k]["normalized_optimal"]) for k in names])
        sd = np.array([sds[k] for k in names])
        for n in (64, 256, 1024):
            noisy = base + rng.standard_normal((4000, len(names))) * sd / math.sqrt(2 * n)
            out[f"{prefix}iqm_noise_sd_at_{n}"] = float(np.std([iqm(x) for x in noisy]))
        out[f"{prefix}levels"] = len(names)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", nargs="*",
                    help="level names, or all (default: those above V* in the committed results)")
    ap.add_argument("--repeats", type=int, default=64, help="64-episode evaluations per level")
    ap.add_argument("--episodes", type=int, default=4096, help="plain episodes per level")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rollouts' keys")
    ap.add_argument("--a2c", nargs="*", default=[], help="levels whose A2C baseline is trained again")
    ap.add_argument("--a2c-episodes", type=int, default=256, help="episodes per block (16 blocks per seed)")
    args = ap.parse_args()
    entries, run_dist = committed(), run_levels()
    names = list(entries) if args.levels == ["all"] else args.levels or above_optimum(entries)
    rows = []
    for name in names:
        # Held-out names are drawn from the run's distribution, as the scoring drew them.
        dist = run_dist if suites.set_index(name) else None
        row = check_level(name, args.repeats, args.episodes, entries.get(name), dist, args.seed)
        if name in args.a2c:
            row.update(retrain_a2c(name, args.a2c_episodes, dist))
        rows.append(row)
        print(json.dumps(row), flush=True)
    far = [r["level"] for r in rows if abs(r["z"]) > 4 or abs(r["eval_z"]) > 4]
    print(json.dumps({"figure": "summary", "levels": len(rows), "beyond_4se": far,
                      "max_abs_z": max((abs(r["z"]) for r in rows), default=None),
                      **episode_noise(rows, entries)}), flush=True)


if __name__ == "__main__":
    main()
