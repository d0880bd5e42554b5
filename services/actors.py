"""Ray actors of meta-training: thin holders of state that call `groove_core`.

`LearnerWorker` holds one slice of the lifetimes — the agents (θ, optimiser states,
envs) and their levels — and runs the jitted meta-gradient on it. Per meta-step it gets
η (once, through the object store), the per-lifetime keys of its rows and which of its
rows end this step, and returns the *mean* meta-gradient of its rows with their count
(so the coordinator can weight by lifetimes), per-lifetime metrics, and the evaluation
of the rows that ended (final, random-policy and optimal returns, from keys the
coordinator hands it). Restarted rows get new levels and the
keys of their fresh agents, which the learner draws itself (agents never travel for a
restart).

`LevelBufferWorker` holds the one global PLR buffer and the antagonist cache; it takes
the scores of ended lifetimes, hands out replacement levels (replayed or freshly
generated) and has the antagonist of every fresh level trained by the scorer pool
(`services.scorers`) from the moment it is handed out.

Both are plain classes (testable in-process); `learner_actor` and `level_buffer_actor`
wrap them as Ray actors with the right resources. All randomness arrives as keys from
the coordinator, so results never depend on which actor ran first.
"""

from __future__ import annotations

import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.lpg import meta
from groove_core.metatrain import MetaTrainConfig, pad_rows, trainer_for


def _rows(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def _set_rows(tree, idx, values):
    return jax.tree.map(lambda a, v: a.at[idx].set(v), tree, values)


def _pad_rows(idx: np.ndarray, *trees):
    """``idx`` [n] and trees of [n, ...] rows padded to the core's bucket sizes (powers
    of two, here ≥ 1: a learner's few ended rows need no more) by repeating row 0."""
    take, _ = pad_rows(np.arange(idx.shape[0]), least=1)
    return (idx[take], *(jax.tree.map(lambda a: np.asarray(a)[take], t) for t in trees))


class LearnerWorker:
    """One learner: a slice of B lifetimes of a `MetaTrainConfig` (``num_lifetimes`` = B)."""

    def __init__(self, cfg: MetaTrainConfig, shard: bool = True):
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        self.cfg = cfg
        trainer = trainer_for(cfg)
        env, agent, rule, mcfg = trainer.env, trainer.agent, trainer.rule, cfg.meta
        # A learner that sees several devices (an actor given several GPUs, or CPU devices
        # forced by XLA_FLAGS) splits its B lifetimes over all of them: the lifetime axis
        # of agents, levels and keys sharded, η replicated; XLA turns the mean over
        # lifetimes into a cross-device reduction. B must divide evenly.
        devices = jax.devices()
        self.mesh = None
        if shard and len(devices) > 1 and cfg.num_lifetimes % len(devices) == 0:
            self.mesh = Mesh(np.array(devices), ("lifetimes",))
            self._row_sharding = NamedSharding(self.mesh, PartitionSpec("lifetimes"))
            self._replicated = NamedSharding(self.mesh, PartitionSpec())
        self._grad = jax.jit(
            lambda eta, agents, levels, keys: meta.batched_meta_gradient(eta, agents, levels, keys, env, agent, rule, mcfg)
        )
        # θ ~ p(θ), optimiser and env states of fresh lifetimes, one key and level per row:
        # per row what the core's `lifetimes.restart` draws for it.
        self._fresh = jax.jit(jax.vmap(lambda k, lv: meta.init_agent_state(k, env, agent, rule, lv, mcfg)))
        self._scatter = jax.jit(_set_rows)
        # `MetaTrainer.evaluate_ended` row by row, from each row's own keys.
        self._evaluate = jax.jit(jax.vmap(trainer.evaluate_row))
        self.agents: meta.AgentState | None = None  # [B, ...]
        self.levels: Any = None  # [B, ...]
        self._faults: list[str] = []
        self._restart_s = 0.0  # jitted restart work since the last meta-step

    def ready(self) -> bool:
        return True

    def pid(self) -> int:
        return os.getpid()

    def inject_fault(self, kind: str) -> None:
        """Fault drills (and tests): ``"nan_gradient"`` makes the next meta-gradient NaN,
        as a numerical blow-up would; the coordinator must skip it and count it."""
        if kind != "nan_gradient":
            raise ValueError(f"unknown fault {kind!r}")
        self._faults.append(kind)

    def devices(self) -> list[str]:
        return [str(d) for d in jax.devices()]

    def accelerators(self) -> dict:
        """The GPUs Ray assigned this learner and what it made visible to JAX."""
        import ray

        return {"gpu_ids": [str(g) for g in ray.get_gpu_ids()], "cuda_visible": os.environ.get("CUDA_VISIBLE_DEVICES")}

    def _put_rows(self, tree):
        """[B, ...] arrays onto the device(s): split over the lifetime axis when sharded."""
        return jax.device_put(tree, self._row_sharding) if self.mesh is not None else jax.device_put(tree)

    def set_lifetimes(self, agents, levels) -> None:
        self.agents, self.levels = self._put_rows(agents), self._put_rows(levels)

    def init_lifetimes(self, keys, levels) -> None:
        """All B rows fresh: agents from ``keys`` (uint32 [B, 2]) on ``levels`` ([B, ...])."""
        t0 = time.perf_counter()
        self.levels = self._put_rows(levels)
        self.agents = jax.block_until_ready(self._fresh(self._put_rows(np.asarray(keys)), self.levels))
        self._restart_s += time.perf_counter() - t0

    def get_agents(self):
        return jax.device_get(self.agents)

    def meta_step(self, eta, keys, ending, eval_keys=None, restart=None) -> dict:
        """K updates of every row driven by ``eta``; ``keys`` uint32 [B, 2] per-row keys,
        ``ending`` bool [B] rows whose lifetime ends with this step, and for those rows
        (in row order) ``eval_keys = (agent keys, random-policy keys)``, uint32 [n, 2]
        each: the keys the core's evaluation gives them. The ended rows are evaluated
        here, so their agents never travel. ``restart``: the `restart` arguments of rows
        that ended last step, applied first (one call per step instead of two)."""
        if restart is not None:
            self.restart(*restart)
        t0 = time.perf_counter()
        if self.mesh is not None:
            eta, keys = jax.device_put(eta, self._replicated), self._put_rows(np.asarray(keys))
        grad, self.agents, metrics = self._grad(eta, self.agents, self.levels, jnp.asarray(keys))
        idx = np.nonzero(np.asarray(ending))[0]
        ended = None
        if idx.size:
            pidx, k_agent, k_random = _pad_rows(idx, *eval_keys)
            out = self._evaluate(
                jnp.asarray(k_agent), jnp.asarray(k_random), _rows(self.agents.params, pidx), _rows(self.levels, pidx)
            )
            final, rand, opt = (np.asarray(x)[: idx.size] for x in jax.device_get(out))
            ended = {"final": final, "random": rand, "optimal": opt}
        jax.block_until_ready((grad, self.agents, metrics))
        # The jitted work alone (meta-gradient, evaluation, the restarts before them),
        # for the coordinator-overhead figure.
        seconds = time.perf_counter() - t0 + self._restart_s
        self._restart_s = 0.0
        if self._faults:
            self._faults.pop(0)
            grad = jax.tree.map(lambda g: jnp.full_like(g, jnp.nan), grad)
        return {
            "grad": jax.device_get(grad),  # mean over this learner's rows
            "count": int(keys.shape[0]),
            "seconds": seconds,
            "metrics": jax.device_get(metrics),  # per row, [B]
            "ended": ended,  # final/random/optimal returns of the ended rows, in row order
        }

    def restart(self, idx, keys, levels) -> None:
        """Rows ``idx`` (int [n]) start over: fresh agents drawn here from ``keys``
        (uint32 [n, 2], the rows' keys of the core's restart) on new ``levels`` ([n, ...]).
        Padded to a power of two by repeating the first row (an identical write), so
        few shapes compile; no agent ever crosses the network for a restart."""
        t0 = time.perf_counter()
        idx, keys, levels = _pad_rows(np.asarray(idx), np.asarray(keys), levels)
        levels = jax.device_put(levels)
        fresh = self._fresh(jnp.asarray(keys), levels)
        self.agents = self._scatter(self.agents, jnp.asarray(idx), fresh)
        self.levels = self._scatter(self.levels, jnp.asarray(idx), levels)
        jax.block_until_ready((self.agents, self.levels))
        self._restart_s += time.perf_counter() - t0


class LevelBufferWorker:
    """The global PLR buffer and antagonist cache of a run with ``cfg.num_lifetimes`` = L
    lifetimes in all; the methods are the curriculum half of `MetaTrainer.step`.

    The cache is a `ScoreBook`: antagonists of fresh levels are trained by the
    ``scorers`` (Ray `Scorer` actors; none: in this process, at once) from the moment
    the levels are handed out, and their returns folded in in order; `lookup` waits
    only for a score that is not in yet.
    """

    def __init__(self, cfg: MetaTrainConfig, scorers: list | None = None, scorer_cpus: float = 1.0):
        from services import scorers as sc

        self.trainer = trainer_for(cfg)
        pool = sc.RayPool(cfg, scorers, scorer_cpus) if scorers else sc.LocalPool(cfg)
        self.book = sc.ScoreBook(self.trainer, pool)
        self.buffer = None

    def ready(self) -> bool:
        return True

    def pid(self) -> int:
        return os.getpid()

    def set_state(self, buffer, cache) -> None:
        self.buffer = jax.device_put(buffer)
        self.book.reset(jax.device_put(cache))

    def get_state(self):
        return jax.device_get((self.buffer, self.book.cache()))

    def lookup(self, ids):
        return self.book.lookup(ids)

    def score_report_sample(self, key, levels, ids, valid, draw, final, optimal, pvl, l1):
        """One call for the curriculum half of a step: score the ended lifetimes (the
        ``valid`` rows of the padded ``levels``/``ids``; their returns and value-loss
        statistics [n]) against the cached antagonist returns — waiting only for a
        score not in yet — report them, and draw a level for each ``draw`` entry of the
        padded list of restarting rows ([P'] bool). Returns ``(new_levels [P'],
        replayed [P'], new_ids [P'], stats, antagonist [n], count [n], scores [n])``."""
        valid = np.asarray(valid)
        if valid.any():
            ant, count = self.book.lookup(np.asarray(ids)[valid])
        else:
            ant, count = np.zeros(0, np.float32), np.ones(0, np.int32)
        self.buffer, level_scores, new_levels, replayed, new_ids = self.trainer.score_report_sample(
            key, self.buffer, levels, ids, valid, final, optimal, ant, count, pvl, l1, draw
        )
        return (*jax.device_get((new_levels, replayed, new_ids)), self.stats(), ant, count, level_scores)

    def refresh_cache(self, key, live_ids, new_levels, new_ids, fresh) -> None:
        """Forget antagonists of levels no longer live; start training those of fresh
        levels (returns at once)."""
        self.book.refresh(key, np.asarray(self.buffer.ids), live_ids, new_levels, new_ids, fresh)

    def stats(self) -> dict:
        out = self.trainer.buffer_metrics(self.buffer)
        out["scorer/waits"] = self.book.waits
        out["scorer/wait_s"] = self.book.wait_s
        out["scorer/in_flight"] = self.book.in_flight
        out["scorer/replaced"] = getattr(self.book.pool, "replaced", 0)
        return out


def actor_env() -> dict:
    """Environment of actor processes: the same persistent compile cache as the driver."""
    env = {}
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    return env


def learner_actor(use_gpu: bool, cpus: float):
    """`LearnerWorker` as a Ray actor with ``cpus`` CPUs (fractional, so more learners than
    cores can share a small machine) and, on GPU clusters, one GPU each. The CPU share is
    the same either way: it is what lets the buffer and scorers fit beside the learners."""
    import ray

    opts = {"num_gpus": 1, "num_cpus": cpus} if use_gpu else {"num_cpus": cpus}
    return ray.remote(**opts, max_restarts=0, runtime_env={"env_vars": actor_env()})(LearnerWorker)


def level_buffer_actor(cpus: float):
    import ray

    return ray.remote(num_cpus=cpus, max_restarts=0, runtime_env={"env_vars": actor_env()})(LevelBufferWorker)

