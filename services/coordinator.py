"""The coordinator: owns the meta-state, steps it, checkpoints it, streams its metrics.

An *engine* holds the state and takes meta-steps: `LocalEngine` runs the core's
single-process loop (`MetaTrainer.step`) in the driver; `RayEngine`
keeps the lifetimes on Ray learners. Either way a snapshot is one `MetaTrainState` of
all N·B lifetimes (η, Adam state, buffer, antagonist cache, lifetimes, keys), which is
what makes a checkpoint complete and a resume exact, whichever engine wrote it.

Per meta-step the coordinator adds throughput to the loop's metrics, averages rows over
``log_every`` steps before handing them to the tracker (a queue put, never a wait), and
every ``checkpoint_every`` steps starts an asynchronous orbax save and renders the
buffer's highest-score levels as PNG artifacts. A stop request (Ctrl-C) is honoured
between steps: the step in flight finishes and is checkpointed.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.metatrain import MetaTrainer, MetaTrainState, trainer_for
from services import checkpoints
from services.config import TrainJobConfig


@dataclass
class StepReport:
    step: int
    metrics: dict
    seconds: float


class LocalEngine:
    """The core's own loop in the driver: one learner's batch, the whole state here."""

    def __init__(self, job: TrainJobConfig):
        if job.num_learners != 1:
            raise ValueError("the driver runs one learner's batch")
        self.trainer: MetaTrainer = trainer_for(job.global_core())
        self.state: MetaTrainState | None = None

    def start(self, state: MetaTrainState) -> None:
        self.state = state

    def step(self) -> dict:
        self.state, metrics = self.trainer.step(self.state)
        metrics["meta/skipped_total"] = int(self.state.skipped_steps)
        return metrics

    @property
    def step_count(self) -> int:
        return int(self.state.step)

    @property
    def eta(self):
        return self.state.eta

    @property
    def skipped_total(self) -> int:
        return int(self.state.skipped_steps)

    def snapshot(self) -> MetaTrainState:
        return self.state

    def close(self) -> None:
        pass


class RayEngine:
    """N `Learner` actors with B lifetimes each and one `LevelBuffer` actor.

    One meta-step, with the keys `MetaTrainer.step` would draw for one batch of N·B:

      1. η goes to the object store once; learner i runs the meta-gradient on its rows
         (rows i·B … i·B+B−1, with those rows' keys), evaluates the rows that end now
         (with the keys the core's evaluation gives them) and returns its mean
         gradient, its count, per-row metrics and those rows' returns;
      2. here: the gradients are averaged weighted by count, clipped, applied (Adam);
         one buffer call scores the ended lifetimes (antagonist returns from its
         cache), reports them and hands out replacement levels, one per ended
         lifetime; the new levels and the core's per-row restart keys go to each
         learner with its next meta-step call, and it draws the fresh agents itself;
      3. the antagonists of the fresh levels are trained by the `Scorer` actors
         (`services.scorers`) while the learners run the next meta-steps; the buffer
         folds their returns into the cache in order, and a lookup waits only for a
         score that is not in yet — so timing never changes a result.
    Every step of that is the core's own jitted function on the same keys, so the run
    equals the single-process run of N·B lifetimes up to the float error of averaging.
    What lives here is the small part of the lifetimes (levels, ids, ages, lengths);
    agents (θ, optimiser and env states) stay on the learners and never travel, except
    to be gathered for a snapshot.

    Faults (a process that dies; see docs/cluster.md for the exact semantics):

    * a learner found dead (its meta-step, restart or snapshot call fails with a
      `RayActorError`) is replaced by a new actor. The step in which that is found
      averages the survivors' gradients, weighted by their counts. The dead learner's
      rows are *lost*: none of them is evaluated or reported (not even one that was
      due to end), and all of them restart on the replacement as fresh lifetimes
      (age 0, θ ~ p(θ)) on levels newly drawn from the buffer, exactly as ended rows
      restart. From then on the run is a valid run, but no longer the one an
      uninterrupted run would have given.
    * the buffer actor found dead is recreated from the buffer and antagonist cache of
      the last checkpoint (kept here when it was taken); what happened to the buffer
      since is lost, the id counter is moved past every id handed out, and the
      antagonists of live levels missing from that cache are trained again.
    * a non-finite averaged meta-gradient is not applied (η and Adam state stay) and is
      counted: ``meta/skipped`` per step, ``meta/skipped_total`` so far.
    """

    def __init__(self, job: TrainJobConfig, use_gpu: bool = False):
        import ray

        from services import actors, scorers

        self.job = job
        self.trainer: MetaTrainer = trainer_for(job.global_core())
        n, b = job.num_learners, job.per_learner
        num_scorers = job.num_scorers
        self.slices = [slice(i * b, (i + 1) * b) for i in range(n)]
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        share = min(1.0, cpus / (n + 1 + num_scorers))  # learners, buffer, scorers fit anywhere
        self._learner_cls = actors.learner_actor(use_gpu, share)
        self._buffer_cls = actors.level_buffer_actor(share)
        self._scorer_cpus = share
        self.learners = [self._learner_cls.remote(job.core()) for _ in range(n)]
        # Antagonists are tabular A2C agents: CPU work, whatever the learners run on.
        self.scorers = [scorers.start_scorer(job.global_core(), share) for _ in range(num_scorers)]
        self.buffer = self._buffer_cls.remote(job.global_core(), self.scorers, share)
        ray.get([a.ready.remote() for a in (*self.learners, *self.scorers, self.buffer)])
        self._apply = jax.jit(self.trainer.apply_gradient)
        # Calls not yet waited for (cache refreshes, a new learner's rows, restarts sent
        # for a snapshot): (learner index or -1 for the buffer, object ref), so a
        # failure names the actor that died.
        self._pending: list[tuple[int, object]] = []
        # Per learner, the restarts of its rows that travel with its next meta-step call
        # ("the replacement levels with its next step"): (rows, keys, levels).
        self._restarts: dict[int, tuple] = {}
        self._dead: set[int] = set()  # learners found dead, not yet replaced
        self.learners_replaced = 0
        self.buffer_restores = 0
        self.timings: dict[str, float] = {}  # seconds of the last step's phases

    # -- state ------------------------------------------------------------------------

    def start(self, state: MetaTrainState) -> None:
        import ray

        s = state
        self.eta, self.opt_state, self.key = s.eta, s.opt_state, s.key
        self.step_n, self.skipped, self.ended_total = s.step, s.skipped_steps, s.lifetimes_ended
        # Here: the small part of the lifetimes (levels, ids, ages, lengths) on the host;
        # the agents live on the learners only (fetched for snapshots).
        host = jax.device_get(s.lifetimes)
        self.life = host.replace(agents=None)
        self._restarts.clear()  # the learners get this state's rows whole
        # The buffer actor's half of the state as last checkpointed (this state, or the
        # last snapshot): what a dead buffer actor is recreated from.
        self._saved = jax.device_get((s.buffer, s.cache))
        self._next_id = int(s.buffer.next_id)  # above every level id handed out so far
        ray.get(
            [lr.set_lifetimes.remote(_rows(host.agents, sl), _rows(host.levels, sl)) for lr, sl in zip(self.learners, self.slices)]
            + [self.buffer.set_state.remote(*self._saved)]
        )
        self._stats = ray.get(self.buffer.stats.remote())
        self.consistent = True

    @property
    def step_count(self) -> int:
        return int(self.step_n)

    @property
    def skipped_total(self) -> int:
        return int(self.skipped)

    def snapshot(self) -> MetaTrainState:
        import ray

        while True:
            self._flush_restarts()
            self._wait()
            if self._dead:  # found dead between steps: their rows restart before reading
                self._recover(sorted(self._dead))
                continue
            agents = []
            for i, lr in enumerate(self.learners):
                try:
                    agents.append(ray.get(lr.get_agents.remote()))
                except ray.exceptions.RayActorError:
                    self._dead.add(i)
            if not self._dead:
                break
        buffer, cache = self._buffer("get_state")
        self._saved = (buffer, cache)
        agents = jax.tree.map(lambda *rows: np.concatenate(rows), *agents)
        return jax.device_put(
            MetaTrainState(
                eta=self.eta,
                opt_state=self.opt_state,
                lifetimes=self.life.replace(agents=agents),
                buffer=buffer,
                cache=cache,
                key=self.key,
                step=self.step_n,
                skipped_steps=self.skipped,
                lifetimes_ended=self.ended_total,
            )
        )

    def _flush_restarts(self) -> None:
        """Send the restarts waiting for a next meta-step now (a snapshot reads agents)."""
        for i, restart in sorted(self._restarts.items()):
            self._pending.append((i, self.learners[i].restart.remote(*restart)))
        self._restarts.clear()

    def _wait(self) -> None:
        """Wait for the calls in flight; note learners that died, recreate a dead buffer."""
        import ray

        pending, self._pending = self._pending, []
        buffer_died = False
        for who, ref in pending:
            try:
                ray.get(ref)
            except ray.exceptions.RayActorError:
                if who < 0:
                    buffer_died = True
                else:
                    self._dead.add(who)
        if buffer_died:
            self._restore_buffer()

    def _buffer(self, method: str, *args):
        """A call on the buffer actor; if it has died, recreate it and call again."""
        import ray

        try:
            return ray.get(getattr(self.buffer, method).remote(*args))
        except ray.exceptions.RayActorError:
            self._restore_buffer()
            return ray.get(getattr(self.buffer, method).remote(*args))

    def close(self) -> None:
        import ray

        for a in (*self.learners, self.buffer, *self.scorers):
            try:
                ray.kill(a)
            except Exception:  # already gone
                pass

    # -- faults -----------------------------------------------------------------------

    def _replace(self, dead) -> None:
        """New actors for the learners in ``dead``; their rows must then be restarted."""
        import ray

        for i in dead:
            try:
                ray.kill(self.learners[i])
            except Exception:  # already gone
                pass
            self.learners[i] = self._learner_cls.remote(self.job.core())
            self.learners_replaced += 1
            self._dead.discard(i)

    def _lost_rows(self, dead) -> np.ndarray:
        lost = np.zeros(self.trainer.cfg.num_lifetimes, bool)
        for i in dead:
            lost[self.slices[i]] = True
        return lost

    def _recover(self, dead) -> None:
        """Between steps: replace dead learners, their rows fresh on new levels. The keys
        are the current key folded with a count of replacements: a fault path, not part
        of the uninterrupted run's key stream."""
        k = jax.random.fold_in(self.key, 0x5EED0000 + self.learners_replaced)
        lost = self._lost_rows(dead)
        self._replace(dead)
        self._route(tuple(jax.random.split(k, 3)), self.life, np.zeros(0, np.int64), None, np.nonzero(lost)[0], set(dead))

    def _restore_buffer(self) -> None:
        """Recreate the buffer actor from the last checkpoint's buffer and cache."""
        import ray

        from groove_core.curriculum import antagonist_cache

        try:
            ray.kill(self.buffer)
        except Exception:
            pass
        buffer, cache = self._saved
        # Ids handed out since that checkpoint are live (or were reported): never reuse them.
        buffer = buffer.replace(next_id=np.int32(max(int(buffer.next_id), self._next_id)))
        self.buffer = self._buffer_cls.remote(self.job.global_core(), self.scorers, self._scorer_cpus)
        self._pending = [(who, ref) for who, ref in self._pending if who >= 0]  # the dead actor's calls
        ray.get(self.buffer.set_state.remote(buffer, cache))
        self.buffer_restores += 1
        if self.trainer.needs_antagonist:
            ids = np.asarray(self.life.level_ids)
            missing = np.asarray(antagonist_cache.lookup(cache, ids)[1]) == 0
            if missing.any():
                k = jax.random.fold_in(self.key, 0x0B0F0000 + self.buffer_restores)
                levels = jax.device_get(self.life.levels)
                self._pending.append((-1, self.buffer.refresh_cache.remote(np.asarray(k), ids, levels, ids, missing)))
        self._stats = ray.get(self.buffer.stats.remote())

    # -- one meta-step (mirrors MetaTrainer.step) ------------------------------------

    def step(self) -> dict:
        # Learners change their rows during a step: if it fails half way, the remote and
        # local halves disagree and no snapshot may be taken (the last checkpoint stands).
        self.consistent = False
        out = self._step()
        self.consistent = True
        return out

    def _step(self) -> dict:
        import ray

        clock = _Clock()
        t, cfg = self.trainer, self.trainer.cfg
        key, k_adv, k_eval, k_levels, k_restart, k_ant = t.step_keys(self.key)
        adv_keys = np.asarray(jax.random.split(k_adv, cfg.num_lifetimes))  # as lt.advance draws them
        life = self.life.replace(age=self.life.age + cfg.meta.num_inner_updates)
        ended = np.asarray(life.age >= life.length)
        eval_keys = _eval_keys(k_eval, ended, self.slices)
        eta_ref = ray.put(jax.device_get(self.eta))
        restarts, self._restarts = self._restarts, {}
        refs = [
            lr.meta_step.remote(eta_ref, adv_keys[sl], ended[sl], ek, restarts.get(i))
            for i, (lr, sl, ek) in enumerate(zip(self.learners, self.slices, eval_keys))
        ]
        clock.tick("dispatch")
        self._wait()  # last step's cache refresh (and any new learner's rows), overlapped
        clock.tick("wait_previous")
        results = {}
        for i, ref in enumerate(refs):
            try:
                results[i] = ray.get(ref)
            except ray.exceptions.RayActorError:
                self._dead.add(i)
        clock.tick("gather")
        alive = sorted(results)
        dead = [i for i in range(len(self.learners)) if i not in results]
        lost = self._lost_rows(dead)

        if alive:
            grad = average_gradients([results[i]["grad"] for i in alive], [results[i]["count"] for i in alive])
            eta, opt_state, grad_norm, finite = self._apply(self.eta, self.opt_state, grad)
            metrics = jax.tree.map(lambda *m: np.concatenate(m), *[results[i]["metrics"] for i in alive])
            out = t.gradient_metrics(metrics, grad_norm, finite)
        else:  # no learner survived: nothing to apply, the step counts as skipped
            eta, opt_state, finite = self.eta, self.opt_state, jnp.bool_(False)
            out = {"meta/skipped": 1}
        clock.tick("apply")

        ended_ok = ended & ~lost  # a lost row is never evaluated, even one due to end
        num_ended = int(ended_ok.sum())
        idx = np.nonzero(ended_ok)[0]
        outcome = None
        if num_ended:
            # Learners return their ended rows in row order, so these are rows idx.
            parts = [results[i]["ended"] for i in alive if results[i]["ended"] is not None]
            final, rand, opt = (np.concatenate([p[k] for p in parts]) for k in ("final", "random", "optimal"))
            outcome = (final, opt, _row_metric(results, self.slices, "pvl", idx), _row_metric(results, self.slices, "l1_value_loss", idx))
        restart = ended_ok | lost
        if restart.any():
            self._replace(dead)
            life, replayed, ant, count, level_scores = self._route(
                (k_levels, k_restart, k_ant), life, idx, outcome, np.nonzero(restart)[0], set(dead)
            )
            clock.tick("route")
            if num_ended:
                out.update(t.ended_metrics(final, rand, opt, ant, count, level_scores, replayed[idx]))
        out["lifetime/ended"] = num_ended
        out.update(self._stats)
        self.eta, self.opt_state, self.life, self.key = eta, opt_state, life, key
        self.step_n = self.step_n + 1
        self.skipped = self.skipped + (1 - finite.astype(jnp.int32))
        self.ended_total = self.ended_total + num_ended
        out["meta/skipped_total"] = int(self.skipped)
        out["fault/learners_replaced"] = self.learners_replaced
        out["fault/buffer_restores"] = self.buffer_restores
        out["fault/lost_lifetimes"] = int(lost.sum())
        clock.tick("metrics")
        self.timings = clock.phases
        self.timings["step"] = clock.total
        jit = [results[i]["seconds"] for i in alive]
        self.timings["learner_max"] = max(jit, default=0.0)
        self.timings["learner_mean"] = float(np.mean(jit)) if jit else 0.0
        out["time/learner_jit_s"] = self.timings["learner_max"]
        out["time/step_s"] = clock.total
        out["time/coordinator_overhead"] = 1.0 - self.timings["learner_max"] / max(clock.total, 1e-12)
        return out

    def _route(self, keys, life, ended_rows, outcome, restart_rows, replaced) -> tuple:
        """Score and report the ended rows (``outcome`` = their final and optimal returns
        and value-loss statistics, or None), hand out levels for ``restart_rows`` (the
        ended rows, and in the fault path the lost ones) and restart them (fresh agents
        on their learners; whole slices on the ``replaced`` learners' new actors), and
        start scoring the fresh levels — one buffer call. Returns ``(lifetimes,
        replayed [L], antagonist [n], count [n], scores [n])`` and makes the lifetimes
        current."""
        from groove_core.metatrain import _take, pad_rows

        t = self.trainer
        k_levels, k_restart, k_ant = keys
        if ended_rows.size:
            padded, valid = pad_rows(ended_rows)
        else:  # only lost rows: nothing to report
            padded, valid = np.zeros(4, np.int64), np.zeros(4, bool)
            outcome = tuple(np.zeros(0, np.float32) for _ in range(4))
        # In an uninterrupted run the rows that restart are the ended rows, so this is
        # the padded list the core's step uses for both.
        rows, draw = pad_rows(restart_rows)
        new_levels, replayed, new_ids, self._stats, ant, count, level_scores = self._buffer(
            "score_report_sample",
            *jax.device_get((k_levels, _take(life.levels, padded))),
            np.asarray(life.level_ids)[padded], valid, draw, *outcome,
        )
        replayed, new_ids = np.asarray(replayed), np.asarray(new_ids)
        self._next_id = max(self._next_id, int(new_ids[draw].max()) + 1)
        fresh = draw & ~replayed
        # The core's `lifetimes.restart`, split: the small fields here, the fresh agents
        # on each learner from the same per-row keys.
        keys = np.asarray(jax.random.split(k_restart, t.cfg.num_lifetimes))
        life = _restarted(life, rows[draw], _rows(new_levels, draw), new_ids[draw], t.cfg.meta.num_inner_updates)
        self.life = life  # the live set from here on (a buffer restore re-scores it)
        for i, (lr, sl) in enumerate(zip(self.learners, self.slices)):
            if i in replaced:  # a new actor: all its rows fresh, now (covers any restart)
                self._restarts.pop(i, None)
                self._pending.append((i, lr.init_lifetimes.remote(keys[sl], _rows(life.levels, sl))))
                continue
            mine = restart_rows[(restart_rows >= sl.start) & (restart_rows < sl.stop)]
            if mine.size:
                self._restarts[i] = (mine - sl.start, keys[mine], _rows(life.levels, mine))
        self._pending.append(
            (-1, self.buffer.refresh_cache.remote(np.asarray(k_ant), np.asarray(life.level_ids), new_levels, new_ids, fresh))
        )
        replayed_rows = np.zeros(t.cfg.num_lifetimes, bool)
        replayed_rows[rows[draw]] = replayed[draw]
        return life, replayed_rows, ant, count, level_scores


def _eval_keys(k_eval, ended: np.ndarray, slices) -> list:
    """Per learner, the keys `MetaTrainer.evaluate_ended` gives its ended rows: the n
    ended rows padded to a bucket P, agent keys ``split(k_agent, P)`` and random-policy
    keys ``split(k_random, P)``, row j of the ended list taking entry j of each."""
    from groove_core.metatrain import MetaTrainer, pad_rows

    idx = np.nonzero(ended)[0]
    if not idx.size:
        return [None] * len(slices)
    ka, kr = (np.asarray(k) for k in MetaTrainer.eval_keys(k_eval, pad_rows(idx)[0].shape[0]))
    out = []
    for sl in slices:
        pos = np.nonzero((idx >= sl.start) & (idx < sl.stop))[0]
        out.append((ka[pos], kr[pos]) if pos.size else None)
    return out


def _restarted(life, rows: np.ndarray, new_levels, new_ids, k: int):
    """`lifetimes.restart` of the host-side fields (no agents): ``rows`` (int [n]) take
    ``new_levels``/``new_ids`` ([n, ...]), age 0 and their levels' lengths."""
    from groove_core.lifetimes import lifetime_lengths

    def put(old, new):
        out = np.array(old)
        out[rows] = np.asarray(new).astype(out.dtype)
        return out

    levels = jax.tree.map(put, life.levels, new_levels)
    return life.replace(
        levels=levels,
        level_ids=put(life.level_ids, new_ids),
        age=put(life.age, np.zeros(rows.shape[0], np.int32)),
        length=put(life.length, lifetime_lengths(np.asarray(levels.lifetime)[rows], k)),
    )


class _Clock:
    """Wall-clock seconds of the phases of one step."""

    def __init__(self):
        self._t0 = self._last = time.perf_counter()
        self.phases: dict[str, float] = {}

    def tick(self, name: str) -> None:
        now = time.perf_counter()
        self.phases[name] = self.phases.get(name, 0.0) + now - self._last
        self._last = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self._t0


def _row_metric(results: dict, slices, name: str, rows: np.ndarray) -> np.ndarray:
    """Per-lifetime metric ``name`` at global ``rows`` (all on learners that answered)."""
    out = np.full(slices[-1].stop, np.nan, np.float32)
    for i, r in results.items():
        out[slices[i]] = np.asarray(r["metrics"][name])
    return out[rows]


def average_gradients(grads: list, counts: list[int]):
    """The mean meta-gradient over all lifetimes from each learner's mean over its own:
    Σ nᵢ·gᵢ / Σ nᵢ (accumulated in float64), so learners of any sizes agree with one
    learner holding every lifetime."""
    c = np.asarray(counts, np.float64)
    return jax.tree.map(
        lambda *g: (sum(ci * np.asarray(x, np.float64) for ci, x in zip(c, g)) / c.sum()).astype(np.asarray(g[0]).dtype),
        *grads,
    )


def _rows(tree, idx):
    return jax.tree.map(lambda a: np.asarray(a)[idx], tree)


class Coordinator:
    """Runs an engine (`LocalEngine`, or `RayEngine`) step by step."""

    def __init__(
        self,
        job: TrainJobConfig,
        checkpointer: checkpoints.Checkpointer,
        tracker=None,
        checkpoint_meta: dict | None = None,
        artifact_dir: str | Path | None = None,
        engine=None,
        metatest_hook=None,
    ):
        self.job = job
        # The state of N learners × B lifetimes is that of one batch of N·B: the same
        # trainer makes it, and describes it to orbax.
        self.trainer: MetaTrainer = trainer_for(job.global_core())
        self.engine = engine if engine is not None else LocalEngine(job)
        self.checkpointer = checkpointer
        self.tracker = tracker
        self.checkpoint_meta = dict(checkpoint_meta or {})
        self.artifact_dir = Path(artifact_dir) if artifact_dir is not None else checkpointer.directory / "artifacts"
        self.last_saved: int | None = None
        self.metatest = metatest_hook

    # -- state ------------------------------------------------------------------------

    def start_fresh(self) -> int:
        self.engine.start(self.trainer.init())
        return self.engine.step_count

    def start_from_checkpoint(self) -> int:
        restored = self.checkpointer.restore(checkpoints.abstract_state(self.trainer))
        self.engine.start(restored.state)
        return restored.step

    def checkpoint(self) -> int:
        state = self.engine.snapshot()
        step = self.checkpointer.save(state, self.checkpoint_meta)
        self.last_saved = step
        if self.tracker is not None and self.job.top_levels:
            out = render_top_levels(state, self.job.top_levels, self.artifact_dir / "levels" / f"step_{step:06d}")
            if out is not None:
                self.tracker.log_artifact(out, f"levels/step_{step:06d}")
        return step

    # -- the loop ---------------------------------------------------------------------

    def run(
        self,
        stop: threading.Event | None = None,
        on_step: Callable[[StepReport], None] | None = None,
    ) -> bool:
        """Step until ``max_steps`` or ``stop``; returns whether it stopped early.

        Checkpoints at the starting step when it has none yet (step 0 of a fresh run),
        every ``checkpoint_every`` steps, and at the end however the loop ends.
        """
        job, engine = self.job, self.engine
        stop = stop or threading.Event()
        if engine.step_count not in self.checkpointer.steps():
            self.checkpoint()
        window = _Window(self.trainer.transitions_per_step())
        try:
            while engine.step_count < job.max_steps and not stop.is_set():
                t0 = time.perf_counter()
                metrics = engine.step()
                step = engine.step_count
                dt = time.perf_counter() - t0
                window.add(metrics, dt)
                if self.tracker is not None and (step % job.log_every == 0 or step == job.max_steps):
                    self.tracker.log_metrics(window.flush(), step)
                if step % job.checkpoint_every == 0:
                    self.checkpoint()
                if self.metatest is not None:
                    self.metatest.on_step(step, engine.eta)
                if on_step is not None:
                    on_step(StepReport(step, metrics, dt))
        finally:
            # However the loop ends (done, stopped, or an error after a good step), the
            # last complete state is on disk.
            if self.tracker is not None and window.steps:
                self.tracker.log_metrics(window.flush(), engine.step_count)
            if self.last_saved != engine.step_count and getattr(engine, "consistent", True):
                self.checkpoint()
            self.checkpointer.wait()
            if self.metatest is not None and engine.step_count >= job.max_steps:
                self.metatest.collect(wait=True)  # the run's last meta-test points
        return engine.step_count < job.max_steps


class _Window:
    """Averages metric rows over a logging window and adds throughput."""

    def __init__(self, transitions_per_step: int):
        self.transitions = transitions_per_step
        self._rows: dict[str, list[float]] = {}
        self.steps = 0
        self.seconds = 0.0

    def add(self, metrics: dict, seconds: float) -> None:
        for k, v in metrics.items():
            v = float(v)
            if math.isfinite(v):
                self._rows.setdefault(k, []).append(v)
        self.steps += 1
        self.seconds += seconds

    def flush(self) -> dict:
        out = {k: float(np.mean(v)) for k, v in self._rows.items()}
        if self.seconds > 0:
            out["throughput/meta_steps_per_s"] = self.steps / self.seconds
            out["throughput/env_steps_per_s"] = self.steps * self.transitions / self.seconds
            out["throughput/seconds_per_step"] = self.seconds / self.steps
        self._rows, self.steps, self.seconds = {}, 0, 0.0
        return out


def top_levels(state: MetaTrainState, k: int):
    """``[(level, score, level_id)]`` of the ``k`` highest-score stored levels."""
    buffer = jax.device_get(state.buffer)
    filled = np.asarray(buffer.filled)
    if not filled.any() or k <= 0:
        return []
    scores = np.where(filled, np.asarray(buffer.scores), -np.inf)
    order = np.argsort(-scores, kind="stable")[: min(k, int(filled.sum()))]
    return [
        (jax.tree.map(lambda leaf, i=i: leaf[i], buffer.levels), float(scores[i]), int(np.asarray(buffer.ids)[i]))
        for i in order
    ]


def render_top_levels(state: MetaTrainState, k: int, directory: Path) -> Path | None:
    """PNGs of the buffer's highest-score levels in ``directory``; None when it is empty."""
    from groove_core.envs.render import render_level

    levels = top_levels(state, k)
    if not levels:
        return None
    directory.mkdir(parents=True, exist_ok=True)
    for rank, (level, score, level_id) in enumerate(levels):
        title = f"rank {rank}, score {score:+.3f}, level {level_id}, step {int(state.step)}"
        render_level(level, directory / f"rank{rank}_level{level_id}.png", title=title)
    return directory
