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

from groove_core.metatrain import MetaTrainer, MetaTrainState, trainer_for
from services.config.job import TrainJobConfig
from services.training import faults, placement, summaries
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

        # What the coordinator holds: η, the optimiser state, the key and the counters.
        self.held = state.replace(lifetimes=None, buffer=None, cache=None)
        host = jax.device_get(state.lifetimes)
        self.restarts = None
        self.next_id = int(state.buffer.next_id)  # above every level id handed out so far
        ray.get([lr.set_lifetimes.remote(jax.tree.map(lambda a, i=i: a[self.rows_of(i)], host))
                 for i, lr in enumerate(self.learners)] + [self.buffer.set_state.remote(state.buffer, state.cache)])
        self.saved = ray.put(jax.device_get((state.buffer, state.cache)))  # what a dead buffer is restored from
        self.saved_step = int(state.step)
        self.buffer_stats = ray.get(self.buffer.stats.remote())
        self.consistent = True

    @property
    def eta(self):
        return self.held.eta

    @property
    def step_count(self) -> int:
        return int(self.held.step)

    @property
    def skipped_total(self) -> int:
        return int(self.held.skipped_steps)

    def flush_restarts(self) -> None:
        """Apply the restarts waiting for the next meta-step now (a snapshot reads rows)."""
        if self.restarts is not None:
            self.pending += [(i, lr.restart.remote(self.restarts)) for i, lr in enumerate(self.learners)]
            self.restarts = None

    def snapshot(self) -> MetaTrainState:
        import ray

        parts = faults.gather_lifetimes(self)
        buffer, cache = faults.call_buffer(self, "get_state")
        self.saved, self.saved_step = ray.put((buffer, cache)), self.step_count
        lifetimes = jax.tree.map(lambda *rows: np.concatenate(rows), *parts)
        return jax.device_put(self.held.replace(lifetimes=lifetimes, buffer=buffer, cache=cache))

    def close(self) -> None:
        for a in (*self.learners, self.buffer, *self.scorers):
            faults.kill(a)

    def fault_counts(self) -> dict:
        return self.faults.counts(self.buffer_stats)

    def go_on_counting(self, counts: dict) -> None:
        self.faults.load(counts)

    # -- one meta-step --------------------------------------------------------------------

    def step(self) -> dict:
        import ray

        # Learners change their rows during a step: if it fails half way, the remote and
        # local halves disagree and no snapshot may be taken (the last checkpoint stands).
        self.consistent = False
        clock = StepClock()
        key, k_learn, k_curriculum, k_antagonist = (np.asarray(k) for k in self.trainer.step_keys(self.held.key))
        eta_ref = ray.put(jax.device_get(self.eta))
        calls = [lr.step.options(num_returns=2).remote(eta_ref, k_learn, self.restarts) for lr in self.learners]
        self.restarts = None
        clock.tick("dispatch")
        faults.wait(self)  # a replacement's fresh start, overlapped
        clock.tick("wait_previous")
        answers = faults.answers(self, [summary for summary, _ in calls])
        clock.tick("gather")
        live = [answers[i] for i in sorted(answers)]
        eta, opt_state, finite, out = summaries.apply_summaries(self._apply, self.eta, self.held.opt_state, live)
        clock.tick("apply")
        dead, lost = faults.dead_rows(self)
        ended = [calls[i][1] for i in sorted(answers) if answers[i]["ended"]]
        evaluated = 0
        if ended or lost.size:
            self.restarts, report = faults.curriculum_call(self, k_curriculum, k_antagonist, lost, ended)
            faults.replace_learners(self, dead, self.restarts)
            self.buffer_stats, evaluated = report["stats"], report["evaluated"]
            self.next_id = max(self.next_id, report["next_id"])
            out.update(report["metrics"])
            clock.tick("curriculum")
        # The step commits here, once every part of it has succeeded.
        h = self.held
        self.held = h.replace(eta=eta, opt_state=opt_state, key=key, step=h.step + 1,
                              skipped_steps=h.skipped_steps + (1 - finite.astype(jnp.int32)),
                              lifetimes_ended=h.lifetimes_ended + evaluated)
        out.update(self.buffer_stats)
        out.update(self.faults.metrics(int(lost.size), len(answers), self.buffer_stats))
        out.update({"lifetime/ended": evaluated, "meta/skipped_total": self.skipped_total})
        clock.tick("metrics")
        self.timings, time_metrics = summaries.timings(clock, live)
        out.update(time_metrics)
        self.consistent = True
        return out
