"""The coordinator: owns the meta-state, steps it, checkpoints it, streams its metrics.

An *engine* (`services.training.engine.Engine`) holds the state and takes meta-steps:
`LocalEngine` runs the core's single-process loop (`MetaTrainer.step`) in the driver;
`services.training.ray_engine.RayEngine` composes the same phases on Ray actors. Either way a snapshot is one `MetaTrainState` of
all N·B lifetimes (η, Adam state, buffer, antagonist cache, lifetimes, keys), which is
what makes a checkpoint complete and a resume exact, whichever engine wrote it.

Per meta-step the coordinator adds throughput to the loop's metrics, averages rows over
``log_every`` steps before handing them to the tracker (a queue put, never a wait), and
every ``checkpoint_every`` steps starts an asynchronous orbax save and renders the
buffer's highest-score levels as PNG artifacts. A stop request (Ctrl-C) is honoured
between steps: the step in flight finishes and is checkpointed.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from groove_core.metatrain import MetaTrainer, MetaTrainState, trainer_for
from groove_core.envs.render import render_level
from services import checkpoints
from services.config.job import TrainJobConfig
from services.runtime import disk
from services.tracking.raw_series import RawSeries
from services.training.engine import LocalEngine
from services.training.stall import StallWatch


@dataclass
class StepReport:
    step: int
    metrics: dict
    seconds: float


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
        # Validation scores still pending in the process that stopped will not arrive:
        # meta-test those checkpoints again (they were kept while pending), so that no
        # validated step is lost to an interruption.
        validation = self.checkpointer.validation
        lost = sorted(validation.pending)
        validation.forget_pending()
        abstract = checkpoints.abstract_state(self.job)
        restored = self.checkpointer.restore(abstract)
        self.engine.start(restored.state)
        self.engine.go_on_counting(restored.meta.get("fault_counts", {}))  # the run's, not this process's
        if self.metatest is not None:
            for step in lost:
                if step in self.checkpointer.steps():
                    self.metatest.launch(step, self.checkpointer.restore(abstract, step=step).state.eta)
        return restored.step

    def checkpoint(self) -> int:
        state = self.engine.snapshot()
        step = self.checkpointer.save(state, {**self.checkpoint_meta, "fault_counts": self.engine.fault_counts()})
        self.last_saved = step
        if self.tracker is not None and self.job.top_levels:
            out = render_top_levels(state, self.job.top_levels, self.artifact_dir / "levels" / f"step_{step:06d}")
            if out is not None:
                self.tracker.log_artifact(out, f"levels/step_{step:06d}")
        return step

    def _upload_series(self, raw: RawSeries) -> None:
        path = raw.snapshot() if self.tracker is not None else None
        if path is not None:
            self.tracker.log_artifact(path, "series")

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
        if self.metatest is not None and engine.step_count == 0:
            self.metatest.on_step(0, engine.eta)  # the untrained η's validation point
        window = _Window(self.trainer.transitions_per_step())
        raw = RawSeries(self.artifact_dir / "series", engine.step_count)
        first = True
        failure = None
        watch = self._stall_watch()
        try:
            while engine.step_count < job.max_steps and not stop.is_set():
                t0 = time.perf_counter()
                metrics = engine.step()
                step = engine.step_count
                dt = time.perf_counter() - t0
                raw.add(step, metrics)
                if first and self.tracker is not None:
                    # A process's first step compiles: its time is its own series, not a rate.
                    self.tracker.log_metrics({"throughput/first_step_s": dt}, step)
                window.add(metrics, 0.0 if first else dt)
                if watch is not None:
                    watch.step_done(step, dt, first)
                first = False
                if self.tracker is not None and (step % job.log_every == 0 or step == job.max_steps):
                    self.tracker.log_metrics(window.flush(), step)
                if step % job.checkpoint_every == 0:
                    self.checkpoint()
                    self._upload_series(raw)
                if self.metatest is not None:
                    self.metatest.on_step(step, engine.eta)
                if on_step is not None:
                    on_step(StepReport(step, metrics, dt))
        except BaseException as e:
            failure = e
            raise
        finally:
            if watch is not None:
                watch.stop()
            # However the loop ends (done, stopped, or an error after a good step), the
            # last complete state is on disk.
            if self.tracker is not None and window.steps:
                self.tracker.log_metrics(window.flush(), engine.step_count)
            if disk.is_full(failure):
                # Nothing more fits: writing would only replace the error with another.
                # A save still in flight ends (and fails) before the error goes up.
                with contextlib.suppress(Exception):
                    self.checkpointer.wait()
            else:
                if self.last_saved != engine.step_count and engine.consistent:
                    self.checkpoint()
                self._upload_series(raw)
                self.checkpointer.wait()
            if self.metatest is not None and engine.step_count >= job.max_steps:
                self.metatest.collect(wait=True)  # the run's last meta-test points
                self.checkpointer.apply_retention()
        return engine.step_count < job.max_steps


    def _stall_watch(self) -> StallWatch | None:
        """A watch that says what a stalled step waits for (engines whose step waits on actors)."""
        describe = getattr(self.engine, "describe_wait", None)
        if describe is None:
            return None
        record = (lambda m, step: self.tracker.log_metrics(m, step)) if self.tracker is not None else None  # noqa: E731
        return StallWatch(describe, lambda line: print(line, flush=True), record).start()


class _Window:
    """Averages metric rows over a logging window and adds throughput."""

    def __init__(self, transitions_per_step: int):
        self.transitions = transitions_per_step
        self._rows: dict[str, list[float]] = {}
        self.steps = 0
        self.timed = 0
        self.seconds = 0.0

    def add(self, metrics: dict, seconds: float) -> None:
        """One step's metrics; ``seconds`` 0 leaves the step out of the rates (the first
        step of a process, which compiles)."""
        for k, v in metrics.items():
            v = float(v)
            if math.isfinite(v):
                self._rows.setdefault(k, []).append(v)
        self.steps += 1
        if seconds > 0:
            self.timed += 1
            self.seconds += seconds

    def flush(self) -> dict:
        out = {k: float(np.mean(v)) for k, v in self._rows.items()}
        if self.seconds > 0:
            out["throughput/meta_steps_per_s"] = self.timed / self.seconds
            out["throughput/env_steps_per_s"] = self.timed * self.transitions / self.seconds
            out["throughput/seconds_per_step"] = self.seconds / self.timed
        self._rows, self.steps, self.timed, self.seconds = {}, 0, 0, 0.0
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
    """Pictures (PNG and SVG) of the buffer's highest-score levels in ``directory``; None when it is empty."""
    levels = top_levels(state, k)
    if not levels:
        return None
    directory.mkdir(parents=True, exist_ok=True)
    for rank, (level, score, level_id) in enumerate(levels):
        title = f"rank {rank}, score {score:+.3f}, level {level_id}, step {int(state.step)}"
        render_level(level, directory / f"rank{rank}_level{level_id}.png", title=title)
    return directory
