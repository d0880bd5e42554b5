"""Single-process meta-training: lifetimes → meta-gradient → Adam → PLR buffer → new levels.

This composes the core's pieces on one device. The distributed service spreads the same
pieces over Ray actors; tests and benchmarks use this loop directly.

One meta-step (``MetaTrainer.step``):
  1. every lifetime does K agent updates driven by η; the mean meta-gradient is taken
     (one jit: `lifetimes.advance` + the optimiser; a non-finite gradient is skipped and
     counted, never applied);
  2. lifetimes that reached their length are evaluated (mean return of the final policy
     over complete episodes, and the random policy's), scored, and reported to the buffer;
  3. replacement levels come from the buffer (replayed w.p. ``replay_prob`` once it is
     filled enough) or fresh from the generator; the antagonist's return of every fresh
     level is trained and cached *when it is handed out*, so it is there when the level's
     lifetime ends (it does not depend on η).
All randomness comes from keys in `MetaTrainState`, so a run is a function of its seed and
resuming from a saved state continues it exactly.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from groove_core import lifetimes as lt
from groove_core.agents.networks import make_agent
from groove_core.curriculum import antagonist_cache, scores
from groove_core.curriculum.plr import BufferState, LevelSampler
from groove_core.envs.levels import LevelDistribution, gridworld_for, sample_level
from groove_core.envs.optimal import optimal_return
from groove_core.evaluation.returns import agent_policy, evaluate_returns, random_policy_return
from groove_core.evaluation.stats import a2c_normalized
from groove_core.evaluation.train import Trainer
from groove_core.lpg.meta import MetaConfig, make_meta_optimizer
from groove_core.lpg.network import init_lpg
from groove_core.lpg.rule import LPGRule
from groove_core.rules.a2c import A2C


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    score: str = "algorithmic_regret"  # see curriculum.scores.SCORE_FUNCTIONS
    capacity: int = 4000
    replay_prob: float = 0.5
    min_fill: float = 0.0  # fraction of capacity stored before replay starts
    prioritisation: str = "rank"
    temperature: float = 0.1
    staleness_coef: float = 0.1

    def sampler(self) -> LevelSampler:
        replay = self.replay_prob if scores.uses_replay(self.score) else 0.0
        return LevelSampler(
            capacity=self.capacity,
            replay_prob=replay,
            min_fill=self.min_fill,
            prioritisation=self.prioritisation,
            temperature=self.temperature,
            staleness_coef=self.staleness_coef,
        )


@dataclasses.dataclass(frozen=True)
class AntagonistConfig:
    algo: str = "a2c"  # "a2c" | "ppo": the hand-designed algorithm of algorithmic regret
    seeds: int = 1  # agent seeds per level, averaged (the cache keeps a running mean)


@dataclasses.dataclass(frozen=True)
class MetaTrainConfig:
    seed: int = 0
    num_lifetimes: int = 512
    meta_lr: float = 1e-4
    meta_clip: float = 1.0  # global-norm clip of the mean meta-gradient
    eval_episodes: int = 64  # complete episodes behind each final return
    stagger: bool = True
    # Train the A2C antagonist on every level even when the score does not need it, so
    # that the A2C-normalised return can be tracked for any curriculum.
    track_normalized_return: bool = True
    meta: MetaConfig = MetaConfig()
    lpg: LPGRule = LPGRule()
    levels: LevelDistribution = LevelDistribution()
    curriculum: CurriculumConfig = CurriculumConfig()
    antagonist: AntagonistConfig = AntagonistConfig()


@struct.dataclass
class MetaTrainState:
    eta: Any
    opt_state: Any
    lifetimes: lt.Lifetimes
    buffer: BufferState
    cache: antagonist_cache.AntagonistCache
    key: jax.Array
    step: jax.Array  # int32 [] meta-steps taken
    skipped_steps: jax.Array  # int32 [] meta-gradients refused as non-finite
    lifetimes_ended: jax.Array  # int32 [] lifetimes completed so far


def _bucket(n: int, least: int = 4) -> int:
    """Pad batch sizes to powers of two (≥ ``least``) so ragged batches compile a few
    times only."""
    return max(least, 1 << (n - 1).bit_length())


def _take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def pad_rows(idx: np.ndarray, least: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Row indices padded to a bucket size (repeating the first) and the valid mask."""
    size = _bucket(idx.shape[0], least)
    padded = np.concatenate([idx, np.full(size - idx.shape[0], idx[0], idx.dtype)])
    return padded, np.arange(size) < idx.shape[0]


def _pad_ids(ids) -> tuple[np.ndarray, np.ndarray]:
    """Level ids [n] padded to a bucket size with id −1, which the antagonist cache skips
    on update and misses on lookup, and the valid mask."""
    ids = np.asarray(ids, np.int32).reshape(-1)
    valid = np.arange(_bucket(max(ids.size, 1))) < ids.size
    return np.where(valid, pad_to(ids, valid), -1).astype(np.int32), valid


def pad_to(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``values`` [n] placed in the valid rows of a padded batch, zeros elsewhere."""
    out = np.zeros(valid.shape[0], values.dtype)
    out[valid] = values
    return out


class MetaTrainer:
    """Holds the static pieces (env, agent, rules, jitted functions) of one configuration."""

    def __init__(self, cfg: MetaTrainConfig):
        self.cfg = cfg
        self.env = gridworld_for(cfg.levels)
        self.agent = make_agent("tabular", self.env)
        self.rule = cfg.lpg
        self.sampler = cfg.curriculum.sampler()
        self.score_fn = scores.get_score_function(cfg.curriculum.score)
        self.optimizer = make_meta_optimizer(cfg.meta_lr, cfg.meta_clip)
        self.needs_antagonist = "antagonist_return" in self.score_fn.needs or cfg.track_normalized_return
        k = cfg.meta.num_inner_updates
        # The longest lifetime a level can have, in whole meta-steps (as `generate` rounds).
        self.max_lifetime = int(lt.lifetime_lengths(np.asarray(cfg.levels.lifetime_range[1]), k))
        antagonist_rule = _antagonist_rule(cfg.antagonist.algo)
        self.antagonist = Trainer(
            self.env,
            self.agent,
            antagonist_rule,
            num_updates=self.max_lifetime,
            num_envs=cfg.meta.num_envs,
            rollout_len=cfg.meta.rollout_len,
            num_eval_episodes=cfg.eval_episodes,
            respect_lifetime=True,
        )
        self._meta_step = jax.jit(self._meta_step_impl)
        self._evaluate = jax.jit(self._evaluate_impl)
        self._train_antagonists = jax.jit(jax.vmap(lambda key, level: self.antagonist.train(key, level).final_return))
        self._sample = jax.jit(self._sample_impl)
        self._report = jax.jit(self.sampler.report_batch)
        self._prune = jax.jit(antagonist_cache.prune)
        self._cache_update = jax.jit(antagonist_cache.update)
        self._cache_lookup = jax.jit(antagonist_cache.lookup)
        self._restart = jax.jit(
            lambda k, life, rows, valid, levels, ids: lt.restart(
                k, life, rows, valid, levels, ids, self.env, self.agent, self.rule, cfg.meta
            )
        )
        self._curriculum = jax.jit(self._curriculum_impl)

    # -- pure pieces ---------------------------------------------------------------------

    def generate(self, key):
        """A fresh level whose lifetime is a whole number of meta-steps (K updates)."""
        level = sample_level(key, self.cfg.levels)
        return level.replace(lifetime=lt.lifetime_lengths(level.lifetime, self.cfg.meta.num_inner_updates))

    def _meta_step_impl(self, eta, opt_state, lifetimes, key):
        grad, lifetimes, metrics, ended = lt.advance(
            eta, lifetimes, key, self.env, self.agent, self.rule, self.cfg.meta
        )
        eta, opt_state, grad_norm, finite = self.apply_gradient(eta, opt_state, grad)
        return eta, opt_state, lifetimes, metrics, ended, grad_norm, finite

    def apply_gradient(self, eta, opt_state, grad):
        """One optimiser step on η (clipping is in the optimiser); a non-finite gradient
        is refused: η and the optimiser state stay. ``(eta, opt_state, grad_norm,
        finite)``; traceable (the distributed engine jits it for its averaged gradient)."""
        grad_norm = optax.global_norm(grad)
        finite = jnp.isfinite(grad_norm)
        updates, new_opt_state = self.optimizer.update(grad, opt_state, eta)
        new_eta = optax.apply_updates(eta, updates)
        keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
        return jax.tree.map(keep, new_eta, eta), jax.tree.map(keep, new_opt_state, opt_state), grad_norm, finite

    @staticmethod
    def eval_keys(key, size: int):
        """Per-row keys of an evaluation batch of ``size`` rows: (agent keys [size],
        random-policy keys [size]). Row j of a padded batch takes entry j of each, so an
        engine that evaluates rows elsewhere reproduces `evaluate_ended` exactly."""
        k_agent, k_random = jax.random.split(key)
        return jax.random.split(k_agent, size), jax.random.split(k_random, size)

    def evaluate_row(self, k_agent, k_random, params, level):
        """One ended lifetime: its final policy's return, the random policy's, the DP optimum."""
        n = self.cfg.eval_episodes
        final = evaluate_returns(k_agent, self.env, agent_policy(self.agent, params), level, n)
        return final, random_policy_return(k_random, self.env, level, n), optimal_return(level)

    def _evaluate_impl(self, key, agents, levels):
        k_agent, k_random = self.eval_keys(key, jax.tree.leaves(levels)[0].shape[0])
        return jax.vmap(self.evaluate_row)(k_agent, k_random, agents.params, levels)

    def _sample_impl(self, key, buffer, active):
        return self.sampler.sample_levels(key, buffer, self.generate, active.shape[0], active)

    def _curriculum_impl(self, key, buffer, levels, ids, valid, final, optimal, antagonist, pvl, l1, draw):
        # Score the ended lifetimes (padded [P]; rows not ``valid`` are ignored by the
        # report), report them, then draw a level for each ``draw`` row of the padded
        # list of restarting rows [P']: one compiled call per pair of bucket sizes.
        outcome = scores.LifetimeOutcome(
            agent_return=final, antagonist_return=antagonist, optimal_return=optimal,
            positive_value_loss=pvl, l1_value_loss=l1,
        )
        level_scores = self.score_fn.fn(outcome).astype(jnp.float32)
        buffer, _ = self.sampler.report_batch(buffer, levels, level_scores, ids, valid)
        buffer, new_levels, replayed, _, new_ids = self.sampler.sample_levels(
            key, buffer, self.generate, draw.shape[0], draw
        )
        return buffer, level_scores, new_levels, replayed, new_ids

    # -- host-side orchestration ---------------------------------------------------------

    def init(self) -> MetaTrainState:
        cfg = self.cfg
        key = jax.random.PRNGKey(cfg.seed)
        k_eta, k_levels, k_life, k_ant, key = jax.random.split(key, 5)
        eta = init_lpg(k_eta, self.rule)
        template = self.generate(jax.random.PRNGKey(0))
        buffer = self.sampler.init(template)
        active = jnp.ones(cfg.num_lifetimes, bool)
        buffer, levels, _, _, ids = self._sample(k_levels, buffer, active)
        # Live entries (buffer + in flight) never exceed capacity + L, so nothing live is evicted.
        cache = antagonist_cache.init(cfg.curriculum.capacity + 2 * cfg.num_lifetimes)
        cache = self._score_antagonists(k_ant, cache, levels, ids, np.ones(cfg.num_lifetimes, bool))
        lifetimes = lt.init(k_life, levels, ids, self.env, self.agent, self.rule, cfg.meta, cfg.stagger)
        return MetaTrainState(
            eta=eta,
            opt_state=self.optimizer.init(eta),
            lifetimes=lifetimes,
            buffer=buffer,
            cache=cache,
            key=key,
            step=jnp.int32(0),
            skipped_steps=jnp.int32(0),
            lifetimes_ended=jnp.int32(0),
        )

    def antagonist_returns(self, key, levels) -> jax.Array:
        """V_φ(antagonist) of each level ([n, ...] → [n]), trained in padded batches."""
        n = jax.tree.leaves(levels)[0].shape[0]
        seeds = self.cfg.antagonist.seeds
        idx = np.repeat(np.arange(n), seeds)
        size = _bucket(idx.shape[0])
        padded = np.concatenate([idx, np.zeros(size - idx.shape[0], idx.dtype)])
        rets = self._train_antagonists(jax.random.split(key, size), _take(levels, padded))
        return jnp.asarray(np.asarray(rets)[: idx.shape[0]].reshape(n, seeds).mean(axis=1))

    def cache_update(self, cache, ids, returns):
        """`antagonist_cache.update` with ``ids``/``returns`` [n] padded to a bucket size by
        id −1 (which the update skips), so it compiles once per bucket, not per n."""
        padded, valid = _pad_ids(ids)
        if not valid.any():
            return cache
        return self._cache_update(cache, padded, pad_to(np.asarray(returns, np.float32).reshape(-1), valid))

    def cache_lookup(self, cache, ids) -> tuple[np.ndarray, np.ndarray]:
        """`antagonist_cache.lookup` of ``ids`` [n] (padded like `cache_update`): ``(mean
        [n], count [n])``, numpy."""
        padded, valid = _pad_ids(ids)
        mean, count = self._cache_lookup(cache, padded)
        return np.asarray(mean)[valid], np.asarray(count)[valid]

    def _score_antagonists(self, key, cache, levels, ids, fresh: np.ndarray):
        """Train and cache the antagonist of every fresh level (``fresh`` bool [n])."""
        if not self.needs_antagonist or not fresh.any():
            return cache
        idx = np.nonzero(fresh)[0]
        rets = self.antagonist_returns(key, _take(levels, idx))
        return self.cache_update(cache, np.asarray(ids)[idx], rets)

    # -- phases of a meta-step, shared with the distributed engine -----------------------

    @staticmethod
    def step_keys(key):
        """``(next_key, k_advance, k_eval, k_levels, k_restart, k_antagonist)``: every draw
        of one meta-step, so any engine that splits the step reproduces this loop."""
        return jax.random.split(key, 6)

    @staticmethod
    def gradient_metrics(metrics, grad_norm, finite) -> dict:
        """Host-side metrics of the meta-gradient phase (per-lifetime ``metrics`` [L])."""
        return {
            "meta/loss": float(-np.mean(np.asarray(metrics["meta_objective"]))),
            "meta/grad_norm": float(grad_norm),
            "meta/skipped": int(not bool(finite)),
            "lifetime/rollout_return": _nanmean(metrics["rollout_return"], np.asarray(metrics["episodes"]) > 0),
            "lifetime/policy_entropy": float(np.mean(np.asarray(metrics["policy_entropy"]))),
            "lifetime/critic_loss": float(np.mean(np.asarray(metrics["critic_loss"]))),
        }

    def evaluate_ended(self, key, agents, levels, num: int):
        """Final, random-policy and DP-optimal returns of ``num`` ended lifetimes whose agents
        and levels are rows ``0..num-1`` of ``agents``/``levels`` (padded to a bucket size).
        Three float arrays [num]."""
        out = self._evaluate(key, agents, levels)
        return tuple(np.asarray(x)[:num] for x in out)

    def score_report_sample(self, key, buffer, levels, ids, valid, final, optimal, antagonist, count, pvl, l1, draw):
        """The curriculum half of a meta-step. Scores the n ended lifetimes (the ``valid``
        rows of the padded ``levels``/``ids`` [P]; their returns, cached antagonist
        returns with ``count`` = seeds cached, and value-loss statistics, [n] each),
        reports them to the buffer, then draws a level, replayed or fresh, for each
        ``draw`` entry ([P'] bool) of the padded list of rows that restart — only for
        those: a step draws as many levels as lifetimes end, not one per lifetime.
        Returns ``(buffer, scores [n], new_levels [P'], replayed [P'], new_ids [P'])``."""
        count = np.asarray(count)
        if self.needs_antagonist and not (count > 0).all():
            raise RuntimeError("antagonist return missing for an ended lifetime's level")
        valid = np.asarray(valid)

        def pad(x):
            return jnp.asarray(pad_to(np.asarray(x, np.float32), valid))

        ant = np.where(count > 0, np.asarray(antagonist, np.float32), np.nan)
        buffer, level_scores, new_levels, replayed, new_ids = self._curriculum(
            key, buffer, levels, jnp.asarray(ids), jnp.asarray(valid),
            pad(final), pad(optimal), pad(ant), pad(pvl), pad(l1), jnp.asarray(draw),
        )
        return buffer, np.asarray(level_scores)[valid], new_levels, np.asarray(replayed), np.asarray(new_ids)

    def ended_metrics(self, final, rand, optimal, antagonist, count, level_scores, replayed) -> dict:
        """Host-side metrics of the lifetimes that ended this step ([n] arrays)."""
        return {
            "lifetime/return": float(final.mean()),
            "lifetime/random_return": float(rand.mean()),
            "lifetime/optimal_return": float(optimal.mean()),
            "lifetime/a2c_return": float(antagonist.mean()) if self.needs_antagonist else float("nan"),
            "lifetime/a2c_normalized_return": _normalized(final, antagonist, rand, count),
            "lifetime/regret": float(np.mean(antagonist - final)) if self.needs_antagonist else float("nan"),
            "lifetime/score": float(level_scores.mean()),
            "buffer/replay_fraction": float(np.mean(replayed)),
        }

    def refresh_cache(self, key, cache, buffer_ids, live_ids, new_levels, new_ids, fresh):
        """Forget antagonists of levels neither stored nor in flight (so the cache's LRU
        eviction never reaches a live entry), then train those of ``fresh`` new levels."""
        cache = self._prune(cache, jnp.concatenate([jnp.asarray(buffer_ids), jnp.asarray(live_ids)]))
        return self._score_antagonists(key, cache, new_levels, jnp.asarray(new_ids), np.asarray(fresh))

    @staticmethod
    def buffer_metrics(buffer: BufferState) -> dict:
        filled = np.asarray(buffer.filled)
        mean = float(np.asarray(buffer.scores)[filled].mean()) if filled.any() else float("nan")
        return {"buffer/size": int(filled.sum()), "buffer/mean_score": mean}

    def step(self, state: MetaTrainState) -> tuple[MetaTrainState, dict]:
        """One meta-step; returns the new state and host-side metrics (floats)."""
        key, k_adv, k_eval, k_levels, k_restart, k_ant = self.step_keys(state.key)
        eta, opt_state, life, metrics, ended, grad_norm, finite = self._meta_step(
            state.eta, state.opt_state, state.lifetimes, k_adv
        )
        out = self.gradient_metrics(metrics, grad_norm, finite)
        buffer, cache = state.buffer, state.cache
        ended_np = np.asarray(ended)
        num_ended = int(ended_np.sum())
        if num_ended:
            idx = np.nonzero(ended_np)[0]
            padded, valid = pad_rows(idx)
            final, rand, opt = self.evaluate_ended(
                k_eval, _take(life.agents, padded), _take(life.levels, padded), num_ended
            )
            ant, count = self.cache_lookup(cache, np.asarray(life.level_ids)[idx])
            # The ended rows are the rows that restart: one padded list serves both.
            buffer, level_scores, new_levels, replayed, new_ids = self.score_report_sample(
                k_levels, buffer, _take(life.levels, padded), life.level_ids[padded], valid,
                final, opt, ant, count, np.asarray(metrics["pvl"])[idx], np.asarray(metrics["l1_value_loss"])[idx],
                valid,
            )
            fresh = valid & ~replayed
            life = self._restart(k_restart, life, jnp.asarray(padded), jnp.asarray(valid), new_levels, new_ids)
            cache = self.refresh_cache(k_ant, cache, buffer.ids, life.level_ids, new_levels, new_ids, fresh)
            out.update(self.ended_metrics(final, rand, opt, ant, count, level_scores, replayed[valid]))
        out["lifetime/ended"] = num_ended
        out.update(self.buffer_metrics(buffer))
        state = MetaTrainState(
            eta=eta,
            opt_state=opt_state,
            lifetimes=life,
            buffer=buffer,
            cache=cache,
            key=key,
            step=state.step + 1,
            skipped_steps=state.skipped_steps + (1 - finite.astype(jnp.int32)),
            lifetimes_ended=state.lifetimes_ended + num_ended,
        )
        return state, out

    def transitions_per_step(self) -> int:
        """Agent env-steps per meta-step (K inner rollouts + the fresh evaluation rollout)."""
        m = self.cfg.meta
        return self.cfg.num_lifetimes * m.num_envs * m.rollout_len * (m.num_inner_updates + 1)


def _antagonist_rule(algo: str):
    if algo == "a2c":
        return A2C()
    if algo == "ppo":
        from groove_core.rules.ppo import PPO

        return PPO()
    raise ValueError(f"unknown antagonist {algo!r}; choose a2c or ppo")


def _nanmean(x, mask) -> float:
    x, mask = np.asarray(x), np.asarray(mask)
    return float(x[mask].mean()) if mask.any() else float("nan")


def _normalized(final, ant, rand, count) -> float:
    """Mean A2C-normalised return over the levels where A2C beats random."""
    norm = a2c_normalized(final, np.where(count > 0, ant, np.nan), rand)
    return float(np.nanmean(norm)) if np.isfinite(norm).any() else float("nan")


@functools.lru_cache(maxsize=8)
def trainer_for(cfg: MetaTrainConfig) -> MetaTrainer:
    """One `MetaTrainer` (and its compiled functions) per configuration."""
    return MetaTrainer(cfg)
