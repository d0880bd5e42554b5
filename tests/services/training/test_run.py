"""`TrainingRun`: the run `groove train` assembles, here without a tracker (as the scaling
benchmark uses it): real orbax checkpoints on disk, the core's loop in the driver."""

from __future__ import annotations

import threading

import jax
import numpy as np

from services.config import job as config
from services.training.engine import LocalEngine
from services.training.run import TrainingRun


def _job(**flags):
    return config.resolve("smoke", overrides=["max_steps=2", "checkpoint_every=1"], flags=flags)


def test_a_run_trains_checkpoints_and_resumes_from_its_last_step(tmp_path):
    job = _job()
    run = TrainingRun.assemble(job, tmp_path / "ckpt")
    try:
        assert isinstance(run.engine, LocalEngine) and not run.uses_ray_learners and run.validation is None
        assert run.learner_devices()[0][0].startswith("cpu:")
        assert run.start(resume=False) == 0
        assert run.run(threading.Event()) is False  # ran to max_steps, not stopped
        assert run.step == 2
        eta = run.engine.eta
    finally:
        run.close()
    assert run.checkpointer.steps() == [0, 1, 2]

    longer = config.resolve("smoke", overrides=["max_steps=3", "checkpoint_every=1"])
    again = TrainingRun.assemble(longer, tmp_path / "ckpt")
    try:
        assert again.start(resume=True) == 2
        for a, b in zip(jax.tree.leaves(again.engine.eta), jax.tree.leaves(eta)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        stop = threading.Event()
        stop.set()  # asked to stop before the first step: the step in flight is none, nothing is lost
        assert again.run(stop) is True and again.step == 2
    finally:
        again.close()
