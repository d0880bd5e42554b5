"""`RayEngine`: the core's two phases on Ray actors, data flowing one way.

One meta-step:
  1. η goes to the object store once. Each `Learner` applies the restarts of its rows
     (the `Restarts` object of the last step, passed by reference straight from the
     buffer actor), runs the learner phase on its rows and returns a small summary to
     the coordinator (summed gradient, count, per-row metrics) and its `Ended` record as
     a separate object.
  2. Here: the summed gradients are added (float64) and η takes one optimiser step.
  3. One buffer call runs the curriculum phase on the learners' `Ended` objects (passed
     by reference: they go learner → buffer) and starts the scorers on the handed-out
     levels; its `Restarts` stays in the object store for the learners' next call.
The coordinator holds η, the optimiser state, the step key, the counters and which
learner holds which rows; levels and lifetimes never pass through it, except gathered
for a snapshot. Every per-row draw is keyed by the global row, so the run equals the
single-process run of all rows up to the float error of adding gradients.

Faults (a learner or the buffer actor that dies) are handled in `services.training.faults`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from groove_core import step_metrics
from groove_core.metatrain import MetaTrainer, MetaTrainState, trainer_for
from groove_core.phases import sum_gradients
from services.config.job import TrainJobConfig
from services.training import faults, placement
from services.training.engine import StepClock


class RayEngine:
    """N `LearnerWorker` actors of B rows each, one `LevelBufferWorker`, M scorers."""

    def __init__(self, job: TrainJobConfig, use_gpu: bool = False):
        import ray

        from services.training import actors, scorers

        self.job = job
        self.trainer: MetaTrainer = trainer_for(job.global_core())
        n, self.per_learner = job.num_learners, job.per_learner
        self.cpu_share = placement.run_share(n + 1 + job.num_scorers)  # learners, buffer, scorers all fit
        self._learner_cls = actors.learner_actor(use_gpu, self.cpu_share)
        self._buffer_cls = actors.level_buffer_actor(self.cpu_share)
        self.learners = [self.new_learner(i) for i in range(n)]
        # Antagonists are tabular A2C agents: CPU work, whatever the learners run on.
        self.scorers = [scorers.start_scorer(job.global_core(), self.cpu_share) for _ in range(job.num_scorers)]
        self.buffer = self.new_buffer()
        ray.get([a.ready.remote() for a in (*self.learners, *self.scorers, self.buffer)])
        self._apply = jax.jit(self.trainer.apply_gradient)
        self.restarts = None  # ObjectRef of the last curriculum phase's Restarts, or None
        self.pending: list[tuple[int, object]] = []  # (learner index, or -1: the buffer; ref)
        self.faults = faults.FaultLog()
        self.timings: dict[str, float] = {}  # seconds of the last step's phases
        self.consistent = True

    def learner_devices(self) -> list[list[str]]:
        import ray

        return ray.get([a.devices.remote() for a in self.learners])

    def new_learner(self, i: int, cpus: float | None = None):
        cls = self._learner_cls if cpus is None else self._learner_cls.options(num_cpus=cpus)
        return cls.remote(self.job.global_core(), i * self.per_learner, self.per_learner)

    def new_buffer(self, cpus: float | None = None):
        cls = self._buffer_cls if cpus is None else self._buffer_cls.options(num_cpus=cpus)
        return cls.remote(self.job.global_core(), self.scorers, self.cpu_share)

    def rows_of(self, i: int) -> np.ndarray:
        return np.arange(i * self.per_learner, (i + 1) * self.per_learner, dtype=np.int32)

    # -- state ----------------------------------------------------------------------------

    def start(self, state: MetaTrainState) -> None:
        import ray

        s = state
        self.eta, self.opt_state, self.key = s.eta, s.opt_state, s.key
        self.step_n, self.skipped, self.ended_total = s.step, s.skipped_steps, s.lifetimes_ended
        host = jax.device_get(s.lifetimes)
        self.restarts = None
        self.next_id = int(s.buffer.next_id)  # above every level id handed out so far
        ray.get([lr.set_lifetimes.remote(jax.tree.map(lambda a, i=i: a[self.rows_of(i)], host))
                 for i, lr in enumerate(self.learners)] + [self.buffer.set_state.remote(s.buffer, s.cache)])
        self.saved = ray.put(jax.device_get((s.buffer, s.cache)))  # what a dead buffer is restored from
        self.saved_step = int(s.step)
        self.buffer_stats = ray.get(self.buffer.stats.remote())
        self.consistent = True

    @property
    def step_count(self) -> int:
        return int(self.step_n)

    @property
    def skipped_total(self) -> int:
        return int(self.skipped)

    @property
    def learners_replaced(self) -> int:
        return self.faults.learners_replaced

    @property
    def buffer_restores(self) -> int:
        return self.faults.buffer_restores

    def flush_restarts(self) -> None:
        """Apply the restarts waiting for the next meta-step now (a snapshot reads rows)."""
        if self.restarts is not None:
            self.pending += [(i, lr.restart.remote(self.restarts)) for i, lr in enumerate(self.learners)]
            self.restarts = None

    def snapshot(self) -> MetaTrainState:
        import ray

        parts = faults.gather_lifetimes(self)
        buffer, cache = faults.call_buffer(self, "get_state")
        self.saved, self.saved_step = ray.put((buffer, cache)), int(self.step_n)
        return jax.device_put(MetaTrainState(
            eta=self.eta, opt_state=self.opt_state,
            lifetimes=jax.tree.map(lambda *rows: np.concatenate(rows), *parts),
            buffer=buffer, cache=cache, key=self.key, step=self.step_n,
            skipped_steps=self.skipped, lifetimes_ended=self.ended_total,
        ))

    def close(self) -> None:
        import ray

        for a in (*self.learners, self.buffer, *self.scorers):
            try:
                ray.kill(a)
            except Exception:  # already gone
                pass

    # -- one meta-step --------------------------------------------------------------------

    def step(self) -> dict:
        # Learners change their rows during a step: if it fails half way, the remote and
        # local halves disagree and no snapshot may be taken (the last checkpoint stands).
        self.consistent = False
        out = self._step()
        self.consistent = True
        return out

    def _step(self) -> dict:
        import ray

        clock = StepClock()
        key, k_learn, k_curriculum, k_antagonist = (np.asarray(k) for k in self.trainer.step_keys(self.key))
        eta_ref = ray.put(jax.device_get(self.eta))
        calls = [lr.step.options(num_returns=2).remote(eta_ref, k_learn, self.restarts) for lr in self.learners]
        self.restarts = None
        clock.tick("dispatch")
        faults.wait(self)  # a replacement's fresh start, overlapped
        clock.tick("wait_previous")
        summaries = {}
        for i, (summary, _) in enumerate(calls):
            try:
                summaries[i] = ray.get(summary)
            except faults.lost_errors():
                self.faults.dead.add(i)
        clock.tick("gather")
        eta, opt_state, finite, out = self._apply_gradients([summaries[i] for i in sorted(summaries)])
        clock.tick("apply")
        dead = sorted(self.faults.dead)
        lost = np.concatenate([self.rows_of(i) for i in dead]) if dead else np.zeros(0, np.int32)
        ended = [calls[i][1] for i in sorted(summaries) if summaries[i]["ended"]]
        evaluated = 0
        if ended or lost.size:
            self.restarts, report = faults.curriculum_call(self, k_curriculum, k_antagonist, lost, ended)
            faults.replace_learners(self, dead, self.restarts)
            self.buffer_stats = report["stats"]
            out.update(report["metrics"])
            self.next_id = max(self.next_id, report["next_id"])
            evaluated = report["evaluated"]
            clock.tick("curriculum")
        out.update(self.buffer_stats)
        out["lifetime/ended"] = evaluated
        # The step commits here, once every part of it has succeeded.
        self.eta, self.opt_state, self.key, self.step_n = eta, opt_state, key, self.step_n + 1
        self.skipped = self.skipped + (1 - finite.astype(jnp.int32))
        self.ended_total = self.ended_total + evaluated
        out["meta/skipped_total"] = int(self.skipped)
        out.update(self.faults.metrics(int(lost.size), len(summaries)))
        clock.tick("metrics")
        jit = [s["seconds"] for s in summaries.values()]
        self.timings = dict(clock.phases, step=clock.total, learner_max=max(jit, default=0.0),
                            learner_mean=float(np.mean(jit)) if jit else 0.0)
        out["time/learner_jit_s"] = self.timings["learner_max"]
        out["time/step_s"] = clock.total
        out["time/coordinator_overhead"] = 1.0 - self.timings["learner_max"] / max(clock.total, 1e-12)
        return out

    def _apply_gradients(self, summaries: list[dict]):
        """``(η, optimiser state, finite, metrics)`` after one optimiser step on the surviving
        learners' summed gradients (float64, then divided by their count); with no learner
        left nothing is applied and the step counts as skipped."""
        if not summaries:
            return self.eta, self.opt_state, jnp.bool_(False), {"meta/skipped": 1}
        count = sum(s["count"] for s in summaries)
        grad = sum_gradients([s["grad"] for s in summaries])
        eta, opt_state, grad_norm, finite = self._apply(self.eta, self.opt_state, grad, count)
        metrics = jax.tree.map(lambda *m: np.concatenate(m), *[s["metrics"] for s in summaries])
        return eta, opt_state, finite, step_metrics.gradient(metrics, grad_norm, finite)
