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

Faults (a learner or the buffer actor that dies) are handled in `services.training.faults`:
its `Workers` holds the actors and the calls in flight on them.
"""

from __future__ import annotations

import jax
import numpy as np
import ray

from groove_core import step_metrics
from groove_core.metatrain import MetaTrainer, MetaTrainState, commit, trainer_for
from services.config.job import TrainJobConfig
from services.training import actors, faults, placement, scorers, summaries
from services.training.engine import StepClock


class RayEngine:
    """N `LearnerWorker` actors of B rows each, one `LevelBufferWorker`, M scorers; the
    learners and the buffer live in a `faults.Workers`, which every call on them goes through."""

    def __init__(self, job: TrainJobConfig, use_gpu: bool = False):
        self.job = job
        self.trainer: MetaTrainer = trainer_for(job.global_core())
        n = job.num_learners
        cpu_share = placement.run_share(n + 1 + job.num_scorers)  # learners, buffer, scorers all fit
        learner_cls = actors.learner_actor(use_gpu, cpu_share)
        buffer_cls = actors.level_buffer_actor(cpu_share)
        # Antagonists are tabular A2C agents: CPU work, whatever the learners run on.
        self.scorers = scorers.start_scorers(job.global_core(), job.num_scorers, cpu_share, job.pending_actor_timeout_s)

        def new_learner(i: int, cpus: float | None, node: str | None, device: bool = True):
            opts = {} if cpus is None else {"num_cpus": cpus}
            if node is not None:  # a rejoin: onto the node that came back, or nowhere
                opts["scheduling_strategy"] = placement.on_node(node)
            if not device:  # a holder of the rows of a learner that no GPU has room for (`faults`)
                opts.update(actors.holder_options())
            cls = learner_cls.options(**opts) if opts else learner_cls
            return cls.remote(job.global_core(), i * job.per_learner, job.per_learner)

        def new_buffer(cpus: float | None):
            cls = buffer_cls if cpus is None else buffer_cls.options(num_cpus=cpus)
            return cls.remote(job.global_core(), self.scorers, cpu_share)

        needs = {"CPU": cpu_share, "GPU": 1.0} if use_gpu else {"CPU": cpu_share}
        self.workers = faults.Workers(new_learner, new_buffer, n, job.per_learner, cpu_share, needs,
                                      actors.node_reducer, pending_bound_s=job.pending_actor_timeout_s)
        self._apply = jax.jit(self.trainer.apply_gradient)
        self.timings: dict[str, float] = {}  # seconds of the last step's phases
        self.consistent = True

    def learner_devices(self) -> list[list[str]]:
        return ray.get([a.devices.remote() for a in self.workers.learners])

    # -- state ----------------------------------------------------------------------------

    def start(self, state: MetaTrainState) -> None:
        # What the coordinator holds: η, the optimiser state, the key and the counters.
        self.held = state.replace(lifetimes=None, buffer=None, cache=None)
        # next_id: above every level id handed out so far.
        self.workers.start(jax.device_get(state.lifetimes), state.buffer, state.cache, int(state.buffer.next_id),
                           int(state.step), self.held.key)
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

    def snapshot(self) -> MetaTrainState:
        parts = self.workers.gather_lifetimes()
        buffer, cache = self.workers.call_buffer("get_state")
        self.workers.save((buffer, cache), self.step_count)
        lifetimes = jax.tree.map(lambda *rows: np.concatenate(rows), *parts)
        return jax.device_put(self.held.replace(lifetimes=lifetimes, buffer=buffer, cache=cache))

    def close(self) -> None:
        self.workers.close()
        for a in self.scorers:
            faults.kill(a)

    def describe_wait(self) -> str:
        """What a step blocked now waits for (`services.training.stall`)."""
        return self.workers.describe_wait()

    def fault_counts(self) -> dict:
        return self.workers.counts()

    def go_on_counting(self, counts: dict) -> None:
        self.workers.log.load(counts)

    # -- one meta-step --------------------------------------------------------------------

    def step(self) -> dict:
        # Learners change their rows during a step: if it fails half way, the remote and
        # local halves disagree and no snapshot may be taken (the last checkpoint stands).
        self.consistent = False
        w = self.workers
        clock = StepClock()
        w.rejoin()  # replacements back onto a node that joined again (a no-op while none did)
        w.wait_for_a_learner()  # every learner held: wait for a GPU rather than count empty steps
        clock.tick("rejoin")
        key, k_learn, k_curriculum, k_antagonist = (np.asarray(k) for k in self.trainer.step_keys(self.held.key))
        sent = jax.device_get(self.eta)
        calls = w.step_learners(ray.put(sent), k_learn)
        clock.tick("dispatch")
        w.wait()  # a replacement's fresh start, overlapped
        clock.tick("wait_previous")
        answers, parts = w.gather([summary for summary, _ in calls], self.job.reduce_per_node)
        clock.tick("gather")
        live = [answers[i] for i in sorted(answers)]
        eta, opt_state, finite, gradient_figures = summaries.apply_summaries(
            self._apply, self.eta, self.held.opt_state, parts, live)
        clock.tick("apply")
        dead, lost = w.dead_rows()
        ended = [calls[i][1] for i in sorted(answers) if answers[i]["ended"]]
        evaluated, ended_figures = 0, {}
        if ended or lost.size:
            report = w.curriculum(k_curriculum, k_antagonist, ended, dead, lost)
            w.buffer_stats, evaluated, ended_figures = report["stats"], report["evaluated"], report["metrics"]
            clock.tick("curriculum")
        self.held = commit(self.held, eta, opt_state, key, finite, evaluated)  # every part succeeded
        w.key = self.held.key
        out = step_metrics.of_step(gradient_figures, ended_figures, evaluated, w.buffer_stats, self.skipped_total)
        out.update(w.metrics(int(lost.size), len(answers)))
        clock.tick("metrics")
        self.timings, time_metrics = summaries.timings(clock, live)
        out.update(time_metrics)
        out.update(summaries.traffic(summaries.nbytes(sent), parts, live, clock.phases["gather"]))
        self.consistent = True
        return out
