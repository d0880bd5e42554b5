"""Train a fresh agent with any `UpdateRule` on one level, then evaluate it.

Used for the antagonist of algorithmic regret (A2C), the baselines and meta-testing (the
learned rule is just another `UpdateRule`, with ``meta_params``). The whole lifetime is
pure JAX: ``make_train`` puts one jit around it (a ``lax.scan`` over agent updates with
the rollout inside) and ``make_train_batch`` vmaps it over levels and keys, so hundreds
of antagonists train together.

`Trainer` exposes the pieces (``init``/``advance``/``finish``) so a host loop can run the
same lifetime in chunks (for a progress bar) without changing its result: every random
draw comes from the key carried in `TrainState`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from groove_core.evaluation.returns import agent_policy, evaluate_returns, random_policy_return
from groove_core.rollout import collect, reset_envs
from groove_core.rules import optim


@struct.dataclass
class TrainState:
    agent_params: Any
    opt_state: Any
    env_state: Any  # leading axis E
    key: jax.Array
    update: jax.Array  # int32 [] agent updates done
    curve_sum: jax.Array  # float32 [P] returns of episodes completed, per chunk of the lifetime
    curve_count: jax.Array  # float32 [P]


@struct.dataclass
class TrainResult:
    final_return: jax.Array  # float32 [] V_φ of the final policy (evaluation episodes)
    random_return: jax.Array  # float32 [] V_φ of the uniform-random policy
    # float32 [P]: mean return of the training episodes that *ended* in each chunk of the
    # lifetime (NaN where none did). A progress signal, not V_φ: a chunk's episodes are
    # not a random sample (early on, those that terminate early are over-represented).
    curve: jax.Array


@dataclasses.dataclass(frozen=True)
class Trainer:
    """One agent lifetime of ``num_updates`` updates (each from ``rollout_len`` × ``num_envs``).

    With ``respect_lifetime`` the level's own ``lifetime`` (if shorter) ends training: the
    updates beyond it still run, because ``num_updates`` is static, but are discarded.
    """

    env: Any
    agent: Any
    rule: Any
    num_updates: int
    num_envs: int = 64
    rollout_len: int = 20
    num_eval_episodes: int = 64
    num_curve_points: int = 20
    respect_lifetime: bool = False

    def lifetime(self, level) -> jax.Array:
        if self.respect_lifetime:
            return jnp.clip(level.lifetime, 1, self.num_updates).astype(jnp.int32)
        return jnp.int32(self.num_updates)

    def init(self, key: jax.Array, level) -> TrainState:
        k_agent, k_env, key = jax.random.split(key, 3)
        env_state = reset_envs(k_env, self.env, level, self.num_envs)
        obs = jax.vmap(self.env.observe, in_axes=(0, None))(env_state, level)
        params = self.agent.init(k_agent, obs)
        points = jnp.zeros(self.num_curve_points, jnp.float32)
        return TrainState(
            agent_params=params,
            opt_state=optim.init_state(self.rule, params),
            env_state=env_state,
            key=key,
            update=jnp.int32(0),
            curve_sum=points,
            curve_count=points,
        )

    def step(self, state: TrainState, level, meta_params=None) -> TrainState:
        """One agent update: collect a rollout with the current policy, then apply the rule."""
        key, k_roll, k_rule = jax.random.split(state.key, 3)
        policy = agent_policy(self.agent, state.agent_params)
        rollout, env_state = collect(k_roll, self.env, policy, state.env_state, level, self.rollout_len)
        params, opt_state, _ = optim.update(
            self.rule, k_rule, self.agent, state.agent_params, state.opt_state, rollout, meta_params
        )
        lifetime = self.lifetime(level)
        active = state.update < lifetime
        if self.respect_lifetime:
            keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
            params = jax.tree.map(keep, params, state.agent_params)
            opt_state = jax.tree.map(keep, opt_state, state.opt_state)
        point = jnp.minimum(state.update * self.num_curve_points // lifetime, self.num_curve_points - 1)
        ended = rollout.dones & active
        return TrainState(
            agent_params=params,
            opt_state=opt_state,
            env_state=env_state,
            key=key,
            update=state.update + 1,
            curve_sum=state.curve_sum.at[point].add(jnp.sum(jnp.where(ended, rollout.episode_returns, 0.0))),
            curve_count=state.curve_count.at[point].add(jnp.sum(ended.astype(jnp.float32))),
        )

    def advance(self, state: TrainState, level, meta_params=None, num: int | jax.Array | None = None):
        """``num`` more updates (default: the whole lifetime). A Python int scans; a traced
        count (one compilation for every chunk size) loops."""
        body = lambda s: self.step(s, level, meta_params)  # noqa: E731
        if num is None:
            num = self.num_updates
        if isinstance(num, int):
            return jax.lax.scan(lambda s, _: (body(s), None), state, None, length=num)[0]
        return jax.lax.fori_loop(0, num, lambda _, s: body(s), state)

    def finish(self, state: TrainState, level) -> TrainResult:
        k_eval, k_random = jax.random.split(jax.random.fold_in(state.key, 1))
        policy = agent_policy(self.agent, state.agent_params)
        count = state.curve_count
        return TrainResult(
            final_return=evaluate_returns(k_eval, self.env, policy, level, self.num_eval_episodes),
            random_return=random_policy_return(k_random, self.env, level, self.num_eval_episodes),
            curve=jnp.where(count > 0, state.curve_sum / jnp.maximum(count, 1.0), jnp.nan),
        )

    def train(self, key: jax.Array, level, meta_params=None) -> TrainResult:
        state = self.advance(self.init(key, level), level, meta_params)
        return self.finish(state, level)


def make_train(env, agent, rule, num_updates: int, **kwargs) -> Callable[..., TrainResult]:
    """Jitted ``train(key, level, meta_params=None) -> TrainResult`` for one level."""
    return jax.jit(Trainer(env, agent, rule, num_updates, **kwargs).train)


def make_train_batch(env, agent, rule, num_updates: int, **kwargs) -> Callable[..., TrainResult]:
    """Jitted ``train(keys [L], levels [L], meta_params=None)``: L lifetimes at once, one per
    (key, level) pair; ``meta_params`` is shared. Results have a leading axis L."""
    trainer = Trainer(env, agent, rule, num_updates, **kwargs)

    def train(keys, levels, meta_params=None):
        return jax.vmap(trainer.train, in_axes=(0, 0, None))(keys, levels, meta_params)

    return jax.jit(train)


def train_batch_chunked(
    trainer: Trainer,
    keys: jax.Array,
    levels,
    meta_params=None,
    chunk: int = 100,
    on_chunk: Callable[[int], None] | None = None,
) -> TrainResult:
    """`make_train_batch`'s lifetime run as host-side chunks of ``chunk`` updates.

    Same draws, same updates; ``on_chunk(n)`` is called after each chunk of n updates
    (progress reporting). Each piece is jitted once, whatever the chunk sizes.
    """
    init = jax.jit(jax.vmap(trainer.init))
    advance = jax.jit(jax.vmap(trainer.advance, in_axes=(0, 0, None, None)))
    finish = jax.jit(jax.vmap(trainer.finish))
    state = init(keys, levels)
    done = 0
    while done < trainer.num_updates:
        n = min(chunk, trainer.num_updates - done)
        state = advance(state, levels, meta_params, jnp.int32(n))
        jax.block_until_ready(state.update)
        done += n
        if on_chunk is not None:
            on_chunk(n)
    return finish(state, levels)
