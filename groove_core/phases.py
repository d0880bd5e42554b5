"""The learner phase of a meta-step, ending in the `Ended` record (`groove_core.records`)
that it hands to the curriculum.

A meta-step is two pure phases that both engines compose (`MetaTrainer.step` on one
device, the Ray engine across actors):

  learner phase     (η, a batch of lifetimes at global rows offset…offset+B−1, step key)
                    → (meta-gradient *sum*, count, per-row metrics, `Ended`, lifetimes)
  curriculum phase  (buffer, antagonist cache, `Ended`, key) → (buffer, `Restarts`, …)
                    (`groove_core.curriculum.curriculum.Curriculum.phase`)

Each is one jitted function of explicit arguments, with fixed shapes (the rows that end
are masked, not picked out on the host), and every per-row draw is ``fold_in(key,
global row)``: however the rows are split over learners, they draw the same numbers.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from groove_core import lifetimes as lt
from groove_core import records
from groove_core.records import Ended
from groove_core.envs.optimal import optimal_return
from groove_core.evaluation.returns import agent_policy, evaluate_returns, random_policy_return


def bucket(n: int, least: int = 4) -> int:
    """Pad batch sizes to powers of two (≥ ``least``) so ragged batches compile a few
    times only."""
    return max(least, 1 << (max(n, 1) - 1).bit_length())


def pad_rows(idx: np.ndarray, least: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``idx`` [n ≥ 1] padded to a bucket size (repeating the first) and the valid mask."""
    size = bucket(idx.shape[0], least)
    padded = np.concatenate([idx, np.full(size - idx.shape[0], idx[0], idx.dtype)])
    return padded, np.arange(size) < idx.shape[0]


def take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def merge_ended(parts, lost_rows=(), template_level=None) -> Ended | None:
    """One `Ended` of several learners' (``parts``, None where a learner had none) and of
    ``lost_rows`` (rows of learners that died: they restart, unevaluated, on levels shaped
    like ``template_level``): valid entries in global row order, padded to a bucket.
    None when nothing ends."""
    parts = [jax.device_get(p) for p in parts if p is not None]
    lost = np.asarray(lost_rows, np.int32).reshape(-1)
    if lost.size:
        template = parts[0].levels if parts else jax.tree.map(lambda x: np.asarray(x)[None], template_level)
        nan = np.full(lost.size, np.nan, np.float32)
        no = np.zeros(lost.size, bool)
        parts.append(Ended(
            rows=lost, valid=~no, evaluated=no, report=no, level_ids=np.full(lost.size, -1, np.int32),
            levels=jax.tree.map(lambda a: np.repeat(np.asarray(a)[:1], lost.size, 0), template),
            final_return=nan, random_return=nan, optimal_return=nan, pvl=nan, l1_value_loss=nan,
        ))
    if not parts:
        return None
    rows = [jax.tree.map(lambda a, v=np.asarray(p.valid): np.asarray(a)[v], p) for p in parts]
    whole = jax.tree.map(lambda *a: np.concatenate(a), *rows)
    if whole.rows.size == 0:
        return None
    order = np.argsort(whole.rows, kind="stable")
    padded, valid = pad_rows(order)
    return take(whole, padded).replace(valid=valid, evaluated=whole.evaluated[padded] & valid,
                                       report=whole.report[padded] & valid)


class LearnerPhase:
    """K updates of a batch of lifetimes, the meta-gradient, and the evaluation of the
    rows that end; `restart` applies a `Restarts` record. Holds the static pieces and the
    jitted functions; all state is in the arguments."""

    def __init__(self, env, agent, rule, meta_cfg, eval_episodes: int, eval_chunk: int = 1):
        self.env, self.agent, self.rule, self.meta_cfg = env, agent, rule, meta_cfg
        self.eval_episodes = eval_episodes
        self.eval_chunk = eval_chunk
        self._advance = jax.jit(
            lambda eta, life, key, rows: lt.advance(eta, life, key, rows, env, agent, rule, meta_cfg)
        )
        self._step = jax.jit(self.traced_step)
        self._restart = jax.jit(self.traced_restart)

    def evaluate_row(self, key, row, params, level):
        """One ended lifetime at global ``row``: its final policy's return, the random
        policy's, the DP optimum (keys ``fold_in(key, row)``)."""
        k_agent, k_random = jax.random.split(jax.random.fold_in(key, row.astype(jnp.uint32)))
        n = self.eval_episodes
        final = evaluate_returns(k_agent, self.env, agent_policy(self.agent, params), level, n)
        # The DP over the env's own table (the level space's grids and objects): the same
        # value, several times faster than over the padded 13×13×2⁸ states.
        optimum = optimal_return(level, self.env.table_size, self.env.table_objects)
        return final, random_policy_return(k_random, self.env, level, n), optimum

    def evaluate_rows(self, key, rows, params, levels):
        """`evaluate_row` over a batch: ``rows`` [N], their agents' ``params`` and ``levels``."""
        return jax.vmap(self.evaluate_row, in_axes=(None, 0, 0, 0))(key, rows, params, levels)

    def evaluate_ended(self, key, rows, life: lt.Lifetimes, ended):
        """``(final, random, optimal)`` float32 [B] returns of the rows where ``ended``
        (bool [B]), NaN elsewhere. On device, in passes of ``eval_chunk`` rows, as many as
        the ended rows need (none when no row ended): fixed shapes, no host sync, and no
        work for the rows that did not end. Traceable."""
        size, chunk = ended.shape[0], self.eval_chunk
        count = jnp.sum(ended.astype(jnp.int32))
        # The ended rows first, then the out-of-range row `size`: it evaluates row 0 and
        # its results are dropped.
        order = jnp.nonzero(ended, size=-(-size // chunk) * chunk, fill_value=size)[0]

        def one_pass(carry):
            i, out = carry
            at = jax.lax.dynamic_slice(order, (i * chunk,), (chunk,))
            src = jnp.minimum(at, size - 1)
            got = self.evaluate_rows(key, rows[src], take(life.agents.params, src), take(life.levels, src))
            return i + 1, tuple(o.at[at].set(g.astype(o.dtype), mode="drop") for o, g in zip(out, got))

        nan = jnp.full(size, jnp.nan, jnp.float32)
        return jax.lax.while_loop(lambda c: c[0] * chunk < count, one_pass, (jnp.int32(0), (nan, nan, nan)))[1]

    def traced_step(self, eta, life: lt.Lifetimes, key, rows):
        """The learner phase on the lifetimes ``life`` at global rows ``rows`` (int32 [B]):
        ``(grad_sum, metrics [B], ended, life)``, ``ended`` an `Ended` of all B rows whose
        ``valid`` marks the rows that ended (they keep their final agents until the next
        restart). Traceable: `MetaTrainer` compiles it into its one call per step."""
        k_advance, k_eval = jax.random.split(key)
        grad_sum, life, metrics, ended = lt.advance(eta, life, k_advance, rows, self.env, self.agent, self.rule,
                                                     self.meta_cfg)
        final, rand, opt = self.evaluate_ended(k_eval, rows, life, ended)
        record = Ended(
            rows=rows, valid=ended, evaluated=ended, report=ended & life.full, level_ids=life.level_ids,
            levels=life.levels, final_return=final, random_return=rand, optimal_return=opt,
            pvl=metrics["pvl"], l1_value_loss=metrics["l1_value_loss"],
        )
        return grad_sum, metrics, record, life

    def traced_restart(self, life: lt.Lifetimes, restarts: records.Restarts, offset) -> lt.Lifetimes:
        """``life`` (rows ``offset …``) with the entries of ``restarts`` for its rows applied. Traceable."""
        return lt.restart(life, restarts, offset, self.env, self.agent, self.rule, self.meta_cfg)

    def step(self, eta, life: lt.Lifetimes, key, offset: int = 0):
        """The learner phase on the rows ``offset … offset+B−1`` held in ``life``, in one
        compiled call. Returns ``(grad_sum, count, metrics [B], ended: Ended | None, life)``
        (`traced_step`'s record; None when no row ended)."""
        rows = jnp.asarray(offset + np.arange(life.size), jnp.int32)
        grad_sum, metrics, record, life = self._step(eta, life, key, rows)
        return grad_sum, life.size, metrics, record if np.asarray(record.valid).any() else None, life

    def restart(self, life: lt.Lifetimes, restarts: records.Restarts | None, offset: int = 0) -> lt.Lifetimes:
        """``life`` with the entries of ``restarts`` for its rows applied (None: unchanged)."""
        if restarts is None:
            return life
        return self._restart(life, restarts, jnp.int32(offset))


def eval_chunk(rows: int, ends_per_step: float) -> int:
    """Rows a learner evaluates in one pass: the power of two at or above the rows
    expected to end per step, at most ``rows``; a typical step then takes one pass, a
    burst (all staggered lifetimes of one length ending together) a few."""
    return max(1, min(rows, bucket(math.ceil(ends_per_step), least=1)))


def sum_gradients(grad_sums: list):
    """Σᵢ gᵢ of several learners' summed meta-gradients, accumulated in float64 (so the
    order of learners does not matter to float error), in the gradient's own dtype."""
    return jax.tree.map(
        lambda *g: np.sum([np.asarray(x, np.float64) for x in g], axis=0).astype(np.asarray(g[0]).dtype), *grad_sums
    )
