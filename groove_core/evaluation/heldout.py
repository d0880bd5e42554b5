"""Meta-testing an update rule on held-out Grid-World levels.

Held-out levels come from the random level distribution under keys of their own (folded
from ``HELDOUT_TAG``), never from the stream meta-training draws its levels from. Fresh
tabular agents train with the rule for each level's lifetime; A2C trains under the same
budget (the normaliser) and the uniform-random policy gives the floor:

    normalised = (R − R_random) / (R_A2C − R_random)

per (seed, level); levels where A2C does not beat random are reported and left out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.envs.levels import LevelDistribution, sample_level
from groove_core.evaluation import stats
from groove_core.evaluation.train import Trainer
from groove_core.rules.a2c import A2C

HELDOUT_TAG = 0x4E1D  # folds held-out keys away from every training key stream


def heldout_levels(num: int, seed: int = 0, dist: LevelDistribution = LevelDistribution()):
    """``num`` held-out levels ([num, ...]), a fixed function of ``seed``."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), HELDOUT_TAG)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num))
    return jax.vmap(lambda k: sample_level(k, dist))(keys)


def train_returns(rule, levels, num_seeds: int, key, max_updates: int, meta_params=None, env=None,
                  num_envs: int = 64, rollout_len: int = 20, eval_episodes: int = 64):
    """Final returns and random-policy returns of fresh tabular agents trained by ``rule``
    on every level for its own lifetime: two float arrays [num_seeds, num_levels].
    ``env`` defaults to the Grid-World whose tables cover every level."""
    env = env or GridWorld("tabular")
    trainer = Trainer(env, make_agent("tabular", env), rule, num_updates=max_updates, num_envs=num_envs,
                      rollout_len=rollout_len, num_eval_episodes=eval_episodes, respect_lifetime=True)
    num_levels = jax.tree.leaves(levels)[0].shape[0]
    keys = jax.random.split(key, num_seeds * num_levels).reshape(num_seeds, num_levels, -1)
    per_level = jax.vmap(trainer.train, in_axes=(0, 0, None))
    per_seed = jax.jit(jax.vmap(per_level, in_axes=(0, None, None)))
    result = per_seed(keys, levels, meta_params)
    return np.asarray(result.final_return), np.asarray(result.random_return)


def evaluate(rule, meta_params, levels, num_seeds: int, seed: int, max_updates: int, a2c_returns=None, **kw) -> dict:
    """Returns, A2C baseline and normalised scores of ``rule`` (with η = ``meta_params``)
    on ``levels``, with aggregate statistics. Pass ``a2c_returns`` [seeds, levels] to
    reuse a baseline (it does not depend on η)."""
    k_rule, k_a2c = jax.random.split(jax.random.PRNGKey(seed))
    returns, random_returns = train_returns(rule, levels, num_seeds, k_rule, max_updates, meta_params, **kw)
    if a2c_returns is None:
        a2c_returns, _ = train_returns(A2C(), levels, num_seeds, k_a2c, max_updates, **kw)
    a2c_mean = a2c_returns.mean(axis=0)  # A2C's return at the same lifetime, mean over seeds
    rand_mean = random_returns.mean(axis=0)
    normalized = stats.a2c_normalized(returns, a2c_mean[None], rand_mean[None])
    return {
        "returns": returns,
        "random_returns": random_returns,
        "a2c_returns": a2c_returns,
        "normalized": normalized,
        "a2c_beats_random": stats.a2c_normalisable(a2c_mean, rand_mean),
        "aggregate": stats.aggregate(normalized),
    }
