"""One training run, assembled in one place: its engine, its checkpoints, its validation
meta-tests and the coordinator that steps them.

`groove train` builds its run here, and so does every experiment (each runs `groove
train`) and the benchmark that times a run's engine (`benchmarks/scaling.py`, with no
tracker): one wiring to read and to change. What belongs to the user's command line stays
in the CLI: creating or reopening the MLflow run and its tags, the registry and its
messages, the progress bar, signals.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from typing import Callable

from services import checkpoints
from services.config import job as config
from services.config.job import TrainJobConfig
from services.runtime.devices import device_names
from services.training.coordinator import Coordinator
from services.training.engine import Engine, LocalEngine
from services.training.periodic_metatest import PeriodicMetatest
from services.training.ray_engine import RayEngine
from services.training.stall import StallWatch


def make_engine(job: TrainJobConfig, use_gpu: bool = False) -> Engine:
    """The engine the job asks for: Ray learners (`RayEngine`), or the core's loop in the
    driver (`LocalEngine`) for one CPU learner (`config.use_ray_learners`)."""
    return RayEngine(job, use_gpu) if config.use_ray_learners(job, use_gpu) else LocalEngine(job)


@dataclasses.dataclass
class TrainingRun:
    """A run's parts. ``validation`` is None when the job validates nothing or the run has
    no tracker to report to; its ``on_new_best`` may be set after assembly (the registry
    needs the checkpointer's validation record first)."""

    job: TrainJobConfig
    checkpointer: checkpoints.Checkpointer
    engine: Engine
    coordinator: Coordinator
    validation: PeriodicMetatest | None

    @classmethod
    def assemble(cls, job: TrainJobConfig, ckpt_dir: Path, *, use_gpu: bool = False, tracker=None,
                 checkpoint_meta: dict | None = None, artifact_dir: Path | None = None) -> TrainingRun:
        """The run of ``job`` that checkpoints into ``ckpt_dir``; with a ``tracker``
        (`services.tracking.Tracker`) it logs there and meta-tests η every
        ``job.metatest_every`` steps. Starts the engine's actors; nothing is trained yet."""
        checkpointer = checkpoints.Checkpointer(ckpt_dir, max_to_keep=job.checkpoints_to_keep, writer=True)
        try:
            engine = make_engine(job, use_gpu)
        except BaseException:
            checkpointer.close()
            raise
        validation = None
        if tracker is not None and job.metatest_every:
            validation = PeriodicMetatest(job, tracker, validation=checkpointer.validation, artifact_dir=artifact_dir)
        coordinator = Coordinator(job, checkpointer, tracker, checkpoint_meta, artifact_dir, engine=engine,
                                  metatest_hook=validation)
        return cls(job, checkpointer, engine, coordinator, validation)

    @property
    def uses_ray_learners(self) -> bool:
        return isinstance(self.engine, RayEngine)

    def learner_devices(self) -> list[list[str]]:
        """The devices each learner's JAX sees (the driver's own for `LocalEngine`)."""
        return self.engine.learner_devices() if self.uses_ray_learners else [device_names()]

    def start(self, resume: bool) -> int:
        """The first state: the last intact checkpoint's (``resume``) or the seed's.
        Returns the meta-step the run goes on from."""
        describe = getattr(self.engine, "describe_wait", None)
        watch = StallWatch(describe, lambda line: print(line, flush=True), starting=True).start() if describe else None
        try:
            return self.coordinator.start_from_checkpoint() if resume else self.coordinator.start_fresh()
        finally:
            if watch is not None:
                watch.stop()

    def run(self, stop: threading.Event, on_step: Callable | None = None) -> bool:
        """Meta-steps up to ``job.max_steps``, or until ``stop`` is set (then the step in
        flight finishes and is checkpointed; returns True)."""
        return self.coordinator.run(stop, on_step=on_step)

    @property
    def step(self) -> int:
        return self.engine.step_count

    def close(self) -> None:
        """The engine's actors stopped and the checkpoints' last writes finished."""
        try:
            self.engine.close()
        finally:
            self.checkpointer.close()
