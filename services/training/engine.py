"""What the coordinator runs: an engine that holds a run's meta-state and steps it.

`LocalEngine` is the core's single-process loop in the driver; `RayEngine`
(`services.training.ray_engine`) composes the same phases on Ray actors. Both snapshot to
one `MetaTrainState` of all lifetimes, so a checkpoint is the same whichever wrote it.
"""

from __future__ import annotations

import time
from typing import Protocol

from groove_core.metatrain import MetaTrainer, MetaTrainState, trainer_for
from services.config.job import TrainJobConfig


class Engine(Protocol):
    trainer: MetaTrainer
    consistent: bool  # False while a failed step left the parts disagreeing: no snapshot then

    def start(self, state: MetaTrainState) -> None: ...
    def step(self) -> dict: ...
    def snapshot(self) -> MetaTrainState: ...
    def close(self) -> None: ...
    def fault_counts(self) -> dict: ...  # the run's fault counts, kept in its checkpoints
    def go_on_counting(self, counts: dict) -> None: ...  # from a checkpoint's fault counts

    @property
    def step_count(self) -> int: ...
    @property
    def skipped_total(self) -> int: ...
    @property
    def eta(self): ...


class LocalEngine:
    """The core's own loop in the driver: one learner's batch, the whole state here."""

    def __init__(self, job: TrainJobConfig):
        if job.num_learners != 1:
            raise ValueError("the driver runs one learner's batch")
        self.trainer: MetaTrainer = trainer_for(job.global_core())
        self.state: MetaTrainState | None = None
        self.consistent = True  # the whole state is here: every snapshot is whole

    def start(self, state: MetaTrainState) -> None:
        self.state = state

    def step(self) -> dict:
        self.state, metrics = self.trainer.step(self.state)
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

    def fault_counts(self) -> dict:
        return {}  # one process, nothing to lose but all of it

    def go_on_counting(self, counts: dict) -> None:
        pass


class StepClock:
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
