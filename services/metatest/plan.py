"""What a meta-test runs: suite requests, tasks (one environment × a group of seeds), and
the plan that adds the A2C normaliser tasks the on-disk cache lacks."""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable

import numpy as np

from groove_core.evaluation import suites
from groove_core.evaluation.suites import Baseline, Budget, EnvOutcome
from services.metatest.baseline_cache import BaselineCache, as_array, baseline_key
from services.runtime.jax_cache import setup_jax_cache

AGGREGATE_KEYS = ("iqm", "iqm_ci", "mean", "mean_ci", "median", "optimality_gap", "optimality_gap_ci")
DEFAULT_GPU_FRACTION = 0.25
PROFILE_TAUS = np.linspace(0.0, 2.0, 41)

@dataclasses.dataclass(frozen=True)
class SuiteRequest:
    suite: str
    envs: tuple[str, ...]
    seeds: int
    budget: Budget  # updates None: each environment's default
    baseline_seeds: int
    env_options: tuple = ()  # (key, value) pairs for AtariVecEnv (tests shorten episodes)
    # The distribution Grid-World level sets (heldout_NNN, validation_NNN) are drawn from;
    # None: the public code's (`suites.HELDOUT_DIST`). A run's validation set uses its own.
    level_dist: Any = None

    def updates(self, env: str) -> int:
        return self.budget.updates or suites.default_updates(self.suite, env, self.level_dist)


@dataclasses.dataclass(frozen=True)
class Task:
    """One piece of work: fresh agents of ``seeds`` trained by ``rule`` on ``env``."""

    suite: str
    env: str
    seeds: tuple[int, ...]
    rule: Any  # the rule as the suite's agents use it (`suites.rule_for` / `baseline_rule`)
    budget: Budget  # with the environment's own number of updates filled in
    role: int  # suites.ROLE_RULE (uses η) or suites.ROLE_BASELINE (A2C)
    env_options: tuple = ()
    level_dist: Any = None

    @property
    def uses_eta(self) -> bool:
        return self.role == suites.ROLE_RULE


def run_task(task: Task, eta) -> EnvOutcome:
    return suites.train_env(task.suite, task.env, task.seeds, task.rule, eta if task.uses_eta else None,
                            task.budget, task.role, dict(task.env_options) or None, task.level_dist)


def ray_task_body(task: Task, eta) -> EnvOutcome:
    setup_jax_cache()  # a Ray worker process: the driver's cache, unless its env names one
    return run_task(task, eta)

# -- planning ------------------------------------------------------------------------------


def _groups(seeds: Iterable[int], size: int) -> list[tuple[int, ...]]:
    seeds = list(seeds)
    return [tuple(seeds[i : i + size]) for i in range(0, len(seeds), max(1, size))]


def _env_identity(suite: str, env: str, level_dist=None):
    if suite == "atari":
        return None, f"atari:{env}"
    e, params = suites.env_and_params(suite, env, level_dist)
    return params, repr(e)


@dataclasses.dataclass
class Plan:
    rule_tasks: list[Task]
    baseline_tasks: list[Task]
    keys: dict  # (suite, env) -> BaselineKey
    cached: dict  # (suite, env) -> {seed: record}


def plan(requests: list[SuiteRequest], rule, cache: BaselineCache, seeds_per_task: int = 1) -> Plan:
    p = Plan([], [], {}, {})
    for req in requests:
        spec = suites.get_suite(req.suite)
        learned = suites.rule_for(req.suite, rule)
        for env in req.envs:
            budget = dataclasses.replace(req.budget, updates=req.updates(env))
            for group in _groups(range(req.seeds), seeds_per_task):
                p.rule_tasks.append(Task(req.suite, env, group, learned, budget, suites.ROLE_RULE, req.env_options,
                                         req.level_dist))
            if spec.normalizer != "a2c":
                continue
            a2c = suites.baseline_rule(req.suite)
            params, env_repr = _env_identity(req.suite, env, req.level_dist)
            key = baseline_key(req.suite, env, budget, budget.updates, a2c, params, env_repr)
            have = cache.lookup(key, range(req.baseline_seeds))
            p.keys[req.suite, env], p.cached[req.suite, env] = key, have
            missing = [s for s in range(req.baseline_seeds) if s not in have]
            for group in _groups(missing, seeds_per_task):
                p.baseline_tasks.append(Task(req.suite, env, group, a2c, budget, suites.ROLE_BASELINE, req.env_options,
                                             req.level_dist))
    return p


def outcome_records(outcome: EnvOutcome, seeds) -> dict[int, dict]:
    return {
        s: {"return": outcome.returns[i], "random_return": outcome.random_returns[i], "curve": outcome.curves[i]}
        for i, s in enumerate(seeds)
    }


def merge_outcomes(outcomes: list[EnvOutcome]) -> EnvOutcome:
    return EnvOutcome(
        returns=np.concatenate([o.returns for o in outcomes]),
        random_returns=np.concatenate([o.random_returns for o in outcomes]),
        curves=np.concatenate([o.curves for o in outcomes]),
        updates=outcomes[0].updates,
        env_steps=outcomes[0].env_steps,
    )


def summarize_baseline(records: dict[int, dict]) -> Baseline:
    """A2C's return (mean over seeds) and the random policy's (mean over the same runs)."""
    rets = np.array([as_array(r["return"])[0] for r in records.values()], np.float64)
    rand = np.array([as_array(r["random_return"])[0] for r in records.values()], np.float64)
    return Baseline(a2c_return=float(np.mean(rets)), random_return=float(np.mean(rand)))
