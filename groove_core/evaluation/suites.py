"""The three meta-test suites: which environments, what budget, which agent, how scores
are normalised, and how one (environment, seeds) piece of work is trained.

    gridworld  held-out random levels (`heldout.heldout_levels`, keys disjoint from any
               training stream) + the five handcrafted levels, each at
               ``HANDCRAFTED_LAYOUTS`` layout seeds (``dense@3``: Dense with layout
               seed 3; a plain ``dense`` is layout 0), because a handcrafted level's
               difficulty depends on where its objects fall; tabular agents, the rule
               as meta-trained (SGD); A2C-normalised. Default budget: each level's own
               lifetime (2500 agent updates for the handcrafted five).
    minatar    asterix, breakout, freeway, space_invaders (gymnax's port, inside jit);
               MLP D(64)-D(64), Adam 5e-4; A2C-normalised at the same budget.
               Default budget: the paper's 100,000 train steps.
    atari      any of the 57 games of the standard random/human table (ALE v5 on the
               host, `envs.atari.train_on_atari`); Nature CNN, Adam 5e-4;
               human-normalised. Default budget: 100,000 train steps.

Budgets count *agent updates* per agent, as the paper's "train steps" do: one update
learns from ``rollout_len`` (20) interactions in each of ``num_envs`` parallel envs, so a
budget of U updates is U × 20 × num_envs environment steps per agent.

Scores. A seed's *return* on a Grid-World level or a MinAtar game is V(π): the mean
undiscounted return of ``eval_episodes`` complete evaluation episodes of the final policy
(actions sampled), as everywhere in the project. On Atari, where evaluation episodes
would cost as much as training on a CPU, it is the mean game score of the last tenth
(at least one, at most 100) of the episodes finished during training.

The work unit is one environment and a tuple of agent seeds, vmapped together inside
one jit for the in-jit suites (`train_env`); the service sends one per Ray task. Each
seed's key depends only on (suite, environment, seed, role), so results do not depend on
how seeds are grouped into tasks.

MinAtar and the ALE are imported by the functions that run them: the GPU image of
`benchmarks/device_check.sh` has neither, and MinAtar alone takes ~4 s to import.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.agents.networks import NatureCNNAgent, make_agent
from groove_core.envs import optimal
from groove_core.envs.atari_scores import atari57_games, human_normalized
from groove_core.envs.levels import LevelDistribution
from groove_core.evaluation import stats
from groove_core.evaluation.level_sets import (  # noqa: F401  (the suite's names, re-exported)
    HANDCRAFTED, HANDCRAFTED_LAYOUTS, HELDOUT_DIST, HELDOUT_SEED, LEVEL_SETS, NUM_HELDOUT, VALIDATION_SEED,
    is_layout_name, set_index, gridworld_env, gridworld_level, handcrafted_layouts, heldout_name, layout_name,
    layout_spread, maze_group, maze_name, maze_parts, split_layout, validation_name,
)
from groove_core.evaluation.train import Trainer
from groove_core.rules.a2c import A2C
from groove_core.rules.optim import NetworkOptimizer

SUITES = ("gridworld", "minatar", "atari")
CURVE_POINTS = 20  # points of a learning curve (fewer when the budget has fewer updates)
DEEP_LR = 5e-4  # Adam step size of the MinAtar and Atari agents (paper, Table 2)
PAPER_TRAIN_STEPS = 100_000  # MinAtar and Atari "train steps" = agent updates

MINATAR = ("asterix", "breakout", "freeway", "space_invaders")
# The Atari subset run when --envs is not given: the whole table is a cluster's job.
ATARI_DEFAULT = ("breakout", "pong", "space_invaders", "ms_pacman", "seaquest")

ROLE_RULE, ROLE_BASELINE = 0, 1  # key streams of the rule under test and of its normaliser


@dataclasses.dataclass(frozen=True)
class Budget:
    """How long and how wide one agent trains. ``updates=None``: the suite's default
    (Grid-World: each level's own lifetime)."""

    updates: int | None = None
    num_envs: int = 64
    rollout_len: int = 20
    eval_episodes: int = 64

    def validate(self) -> None:
        for name in ("num_envs", "rollout_len", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.updates is not None and self.updates < 1:
            raise ValueError(f"updates must be >= 1, got {self.updates}")


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str
    agent: str  # agent network kind (make_agent)
    normalizer: str  # "a2c" | "human"
    default_updates: int | None  # None: per environment (Grid-World level lifetimes)
    num_envs: int  # parallel envs per agent
    baseline_seeds: int  # A2C seeds behind each normaliser (mean over them)

    def env_names(self, num_heldout: int = NUM_HELDOUT) -> tuple[str, ...]:
        """Every environment of the suite (Atari: the 57 games)."""
        if self.name == "gridworld":
            return tuple(heldout_name(i) for i in range(num_heldout)) + handcrafted_layouts()
        if self.name == "minatar":
            return MINATAR
        return atari57_games()

    def default_envs(self, num_heldout: int = NUM_HELDOUT) -> tuple[str, ...]:
        return ATARI_DEFAULT if self.name == "atari" else self.env_names(num_heldout)

    def resolve_envs(self, names, num_heldout: int = NUM_HELDOUT) -> tuple[str, ...]:
        """``names`` checked against the suite (``heldout`` and ``handcrafted`` stand for
        their Grid-World groups); ValueError naming the first unknown one."""
        if not names:
            return self.default_envs(num_heldout)
        known = self.env_names(num_heldout)
        groups = {"heldout": known[:num_heldout], "handcrafted": handcrafted_layouts()} if self.name == "gridworld" else {}
        out: list[str] = []
        for name in names:
            for n in groups.get(name) or (maze_group(name) if self.name == "gridworld" else None) or (name,):
                if n not in known and not (self.name == "gridworld" and _named_level(n)):
                    raise ValueError(f"unknown {self.name} environment {n!r}; {self._choices(known)}")
                if n not in out:
                    out.append(n)
        return tuple(out)

    def _choices(self, known) -> str:
        if self.name == "gridworld":
            return (f"choose heldout_000 … {heldout_name(len(known) - len(handcrafted_layouts()) - 1)}, "
                    f"{', '.join(HANDCRAFTED)} (or NAME@LAYOUT), heldout or handcrafted, a maze (maze_007, "
                    f"maze_g1_007, maze7_g1_007, openmaze_g1_007, maze150_g1_007) or a maze set (maze_g1:64)")
        if self.name == "atari":
            return "choose a snake_case game of the Atari-57 table, e.g. breakout, ms_pacman"
        return f"choose from {', '.join(known)}"

    def budget(self, updates: int | None = None, num_envs: int | None = None, eval_episodes: int = 64) -> Budget:
        return Budget(
            updates=self.default_updates if updates is None else updates,
            num_envs=self.num_envs if num_envs is None else num_envs,
            eval_episodes=eval_episodes,
        )


def _named_level(name: str) -> bool:
    """A Grid-World level named outside the suite's default list."""
    return bool(is_layout_name(name) or name in HANDCRAFTED or name.startswith("validation_") and set_index(name)
                or maze_parts(name))


SUITE_SPECS = {
    "gridworld": Suite("gridworld", "tabular", "a2c", None, num_envs=64, baseline_seeds=5),
    "minatar": Suite("minatar", "mlp", "a2c", PAPER_TRAIN_STEPS, num_envs=64, baseline_seeds=5),
    "atari": Suite("atari", "cnn", "human", PAPER_TRAIN_STEPS, num_envs=16, baseline_seeds=0),
}


def get_suite(name: str) -> Suite:
    if name not in SUITE_SPECS:
        raise ValueError(f"unknown suite {name!r}; choose from {', '.join(SUITES)}")
    return SUITE_SPECS[name]


# -- rules per suite ---------------------------------------------------------------------


def rule_for(suite: str, rule):
    """The learned rule as a suite's agents use it: tabular agents take it as meta-trained
    (SGD at its own rates); deep agents step with Adam 5e-4 on every head, as the paper's
    MinAtar and Atari agents do. The LPG network itself (and so η's shape) is unchanged."""
    if get_suite(suite).agent == "tabular":
        return rule
    return dataclasses.replace(rule, optimizer="adam", policy_lr=DEEP_LR, y_lr=DEEP_LR)


def baseline_rule(suite: str) -> A2C:
    """The A2C whose returns normalise a suite's scores."""
    if get_suite(suite).agent == "tabular":
        return A2C()  # the public code's tabular settings: SGD actor 40, critic 4
    return A2C(opt=NetworkOptimizer("adam", policy_lr=DEEP_LR, value_lr=DEEP_LR))


# -- environments ------------------------------------------------------------------------


def env_and_params(suite: str, name: str, dist: LevelDistribution | None = None):
    """``(env, params)`` of an in-jit environment (``dist``: of Grid-World level sets)."""
    if suite == "gridworld":
        return gridworld_env(name, dist), gridworld_level(name, dist)
    if suite == "minatar":
        from groove_core.envs.minatar import MinAtar

        env = MinAtar(name)
        return env, env.default_params
    raise ValueError(f"suite {suite!r} does not run inside jit")


def default_updates(suite: str, name: str, dist: LevelDistribution | None = None) -> int:
    """The budget of ``name`` when none is given."""
    spec = get_suite(suite)
    if spec.default_updates is not None:
        return spec.default_updates
    return int(gridworld_level(name, dist).lifetime)


# -- keys --------------------------------------------------------------------------------


def _tag(text: str) -> int:
    return zlib.crc32(text.encode()) & 0x7FFFFFFF


def seed_key(suite: str, env: str, seed: int, role: int = ROLE_RULE) -> jax.Array:
    """The key of one agent: a function of (suite, environment, seed, role) only."""
    key = jax.random.fold_in(jax.random.PRNGKey(_tag(suite)), _tag(env))
    return jax.random.fold_in(jax.random.fold_in(key, role), seed)


def seed_int(suite: str, env: str, seed: int, role: int = ROLE_RULE) -> int:
    """An integer seed for host-side environments (ALE), derived like `seed_key`."""
    return int(jax.random.randint(seed_key(suite, env, seed, role), (), 0, 2**31 - 1))


# -- training one (environment, seeds) piece --------------------------------------------


@dataclasses.dataclass
class EnvOutcome:
    """Host-side results of S seeds on one environment."""

    returns: np.ndarray  # float64 [S] final returns (see the module docstring)
    random_returns: np.ndarray  # float64 [S] uniform-random policy (NaN on Atari)
    curves: np.ndarray  # float64 [S, P] training-episode returns per chunk (NaN: none ended); P = min(20, updates)
    updates: int
    env_steps: int  # per seed


@functools.lru_cache(maxsize=16)
def _jitted(trainer: Trainer):
    """init / advance (traced count: one compilation for every budget) / finish over seeds."""
    init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))
    advance = jax.jit(jax.vmap(trainer.advance, in_axes=(0, None, None, None)))
    finish = jax.jit(jax.vmap(trainer.finish, in_axes=(0, None)))
    return init, advance, finish


def train_env(suite: str, env_name: str, seeds, rule, meta_params=None, budget: Budget = Budget(),
              role: int = ROLE_RULE, env_options: dict | None = None,
              level_dist: LevelDistribution | None = None) -> EnvOutcome:
    """Train fresh agents with ``rule`` (η = ``meta_params``) on one environment, one per
    seed in ``seeds``; in-jit suites vmap the seeds, Atari trains them one after another.
    ``rule`` is used as given (see `rule_for`). ``env_options`` go to `AtariVecEnv`;
    ``level_dist`` is the distribution of Grid-World level sets (default `HELDOUT_DIST`)."""
    budget.validate()
    seeds = tuple(int(s) for s in seeds)
    updates = budget.updates or default_updates(suite, env_name, level_dist)
    if suite == "atari":
        return _train_atari(env_name, seeds, rule, meta_params, budget, updates, role, env_options)
    env, params = env_and_params(suite, env_name, level_dist)
    respect = suite == "gridworld"
    if respect:
        # The budget becomes the level's lifetime: the curve's chunks then span it.
        params = params.replace(lifetime=jnp.int32(updates))
    trainer = Trainer(env, make_agent(get_suite(suite).agent, env), rule, num_updates=updates,
                      num_envs=budget.num_envs, rollout_len=budget.rollout_len,
                      num_eval_episodes=budget.eval_episodes, num_curve_points=min(CURVE_POINTS, updates),
                      respect_lifetime=respect)
    init, advance, finish = _jitted(trainer)
    keys = jnp.stack([seed_key(suite, env_name, s, role) for s in seeds])
    state = advance(init(keys, params), params, meta_params, jnp.int32(updates))
    result = jax.device_get(finish(state, params))
    return EnvOutcome(
        returns=np.asarray(result.final_return, np.float64),
        random_returns=np.asarray(result.random_return, np.float64),
        curves=np.asarray(result.curve, np.float64),
        updates=updates,
        env_steps=updates * budget.rollout_len * budget.num_envs,
    )


def atari_score(returns: np.ndarray) -> float:
    """Mean of the last tenth (≥ 1, ≤ 100) of the episodes finished in training; NaN if none."""
    if returns.size == 0:
        return float("nan")
    k = min(100, max(1, math.ceil(returns.size / 10)))
    return float(np.mean(returns[-k:]))


def curve_points(per_update: np.ndarray, points: int = CURVE_POINTS) -> np.ndarray:
    """A per-update curve (NaN where no episode ended) averaged into ``points`` chunks."""
    per_update = np.asarray(per_update, np.float64)
    out = np.full(points, np.nan)
    for i, chunk in enumerate(np.array_split(per_update, points)):
        finite = chunk[np.isfinite(chunk)]
        if finite.size:
            out[i] = finite.mean()
    return out


def _train_atari(game, seeds, rule, meta_params, budget, updates, role, env_options) -> EnvOutcome:
    from groove_core.envs.atari import AtariVecEnv, train_on_atari

    with AtariVecEnv(game, 1, 0) as probe:
        agent = NatureCNNAgent(num_actions=probe.num_actions)
    scores, curves = [], []
    for s in seeds:
        out = train_on_atari(game, agent, rule, updates, budget.num_envs, budget.rollout_len,
                             seed_int("atari", game, s, role), meta_params=meta_params, env_options=env_options)
        scores.append(atari_score(out["returns"]))
        curves.append(curve_points(out["curve"], min(CURVE_POINTS, updates)))
    return EnvOutcome(
        returns=np.asarray(scores, np.float64),
        random_returns=np.full(len(seeds), np.nan),
        curves=np.asarray(curves, np.float64).reshape(len(seeds), -1),
        updates=updates,
        env_steps=updates * budget.rollout_len * budget.num_envs,
    )


# -- normalisation -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Baseline:
    """A normaliser of one environment: A2C's and the random policy's mean return."""

    a2c_return: float
    random_return: float


def normalize(suite: str, env_name: str, returns, baseline: Baseline | None = None,
              optimal: float | None = None) -> np.ndarray:
    """Scores of ``returns`` [S]: A2C-normalised (Grid-World, MinAtar; NaN where the level
    is not `stats.a2c_normalisable`, given its V* ``optimal`` where known) or
    human-normalised (Atari)."""
    if get_suite(suite).normalizer == "human":
        return np.asarray(human_normalized(env_name, returns), np.float64)
    if baseline is None:
        raise ValueError(f"{suite} scores need an A2C baseline for {env_name!r}")
    return stats.a2c_normalized(returns, baseline.a2c_return, baseline.random_return, optimal)


_optimal_return = jax.jit(optimal.optimal_return, static_argnums=(1, 2))


@functools.lru_cache(maxsize=1024)
def optimal_return(name: str, dist: LevelDistribution | None = None) -> float | None:
    """V* of a Grid-World level: the DP optimum's expected episodic return from its start,
    the ceiling of the antagonist-free normalisation (`stats.optimal_normalized`); None for
    a name that is no level of the suite (a test's stand-in). A level is a fixed function
    of (name, dist), so its V* is computed once per process, however often a run validates."""
    if not (set_index(name) or _named_level(name)):
        return None
    env = gridworld_env(name, dist)  # the DP over the env's own table, as the learner phase's
    return float(_optimal_return(gridworld_level(name, dist), env.table_size, env.table_objects))


def fraction_below(scores_by_env: dict[str, np.ndarray], threshold: float = 0.75) -> dict[str, Any]:
    """The paper's robustness figure: of the normalisable environments, how many have a
    mean normalised score (over seeds) under ``threshold`` of A2C's."""
    means = {k: float(np.mean(v)) for k, v in scores_by_env.items() if np.all(np.isfinite(v))}
    below = sorted(k for k, m in means.items() if m < threshold)
    return {
        "threshold": threshold,
        "fraction": len(below) / len(means) if means else float("nan"),
        "count": len(below),
        "of": len(means),
        "envs": below,
    }
