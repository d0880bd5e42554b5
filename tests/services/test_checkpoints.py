"""Orbax checkpoints of the whole meta-state: exact round trip, exact resume, damage detected.

Uses the smoke preset's trainer (shared through `trainer_for`, so its jitted functions
compile once per test process).
"""

from __future__ import annotations

import shutil

import jax
import numpy as np
import pytest

from groove_core.metatrain import MetaTrainState, trainer_for
from services.config import job as config
from services import checkpoints
from services.checkpoints import Checkpointer, CheckpointWarning
from services.runtime.errors import RuntimeFailure

from tree_checks import assert_trees_equal

TOTAL, SPLIT = 5, 2  # uninterrupted meta-steps; the step the resumed run restarts from


@pytest.fixture(scope="module")
def job():
    return config.resolve("smoke")


@pytest.fixture(scope="module")
def trainer(job):
    return trainer_for(job.core())


@pytest.fixture(scope="module")
def run(trainer, tmp_path_factory):
    """An uninterrupted run of TOTAL steps, checkpointed (without stopping) at SPLIT."""
    directory = tmp_path_factory.mktemp("run") / "ckpt"
    ckpt = Checkpointer(directory, max_to_keep=5)
    state = trainer.init()
    states = [state]
    for _ in range(TOTAL):
        if int(state.step) == SPLIT:
            ckpt.save(state, {"run_id": "r0"})
        state, _ = trainer.step(state)
        states.append(state)
    ckpt.close()
    return directory, states


def test_abstract_state_matches_init(trainer, run):
    _, states = run
    abstract = trainer.abstract_state()
    assert jax.tree.structure(abstract) == jax.tree.structure(states[0])
    for a, x in zip(jax.tree.leaves(abstract), jax.tree.leaves(states[0])):
        assert (a.shape, a.dtype) == (x.shape, x.dtype)


def test_round_trip_is_exact_leaf_by_leaf(trainer, run, tmp_path, job):
    _, states = run
    # Lifetimes have ended and restarted, the buffer holds levels.
    state = next(s for s in states if int(s.lifetimes_ended) > 0 and bool(s.buffer.filled.any()))
    ckpt = Checkpointer(tmp_path / "c")
    ckpt.save(state, {"run_id": "abc", "config": config.to_dict(job)})
    ckpt.close()
    back = Checkpointer(tmp_path / "c").restore(trainer.abstract_state())
    assert isinstance(back.state, MetaTrainState) and back.step == int(state.step)
    assert_trees_equal(back.state, state)
    assert back.meta["run_id"] == "abc" and back.meta["format_version"] == checkpoints.FORMAT_VERSION
    assert config.from_dict(back.meta["config"]) == job
    assert back.meta["checksum"] == checkpoints.state_checksum(state)


def test_resume_equals_the_uninterrupted_run(trainer, run):
    directory, states = run
    # A fresh checkpointer and state from disk; only the (stateless) trainer is shared.
    restored = Checkpointer(directory).restore(trainer.abstract_state())
    assert restored.step == SPLIT
    state = restored.state
    for _ in range(TOTAL - SPLIT):
        state, _ = trainer.step(state)
    final = states[-1]
    assert int(state.step) == TOTAL
    # η exactly, and with it everything else the run carries.
    assert_trees_equal(state.eta, final.eta)
    assert_trees_equal(state, final)
    # The run did move: a resume that ignored the checkpoint would not match.
    assert not np.array_equal(np.asarray(jax.tree.leaves(final.eta)[0]), np.asarray(jax.tree.leaves(states[0].eta)[0]))


def _save_two(run, directory):
    _, states = run
    ckpt = Checkpointer(directory, max_to_keep=5)
    ckpt.save(states[1], {"run_id": "r"})
    ckpt.save(states[2], {"run_id": "r"})
    ckpt.close()
    return states


def _damage_truncate(step_dir):
    files = sorted((p for p in (step_dir / "state").rglob("*") if p.is_file() and p.stat().st_size > 64),
                   key=lambda p: -p.stat().st_size)
    with open(files[0], "r+b") as f:
        f.truncate(files[0].stat().st_size // 2)


def _damage_delete_arrays(step_dir):
    for data_dir in (step_dir / "state").rglob("d"):
        shutil.rmtree(data_dir)


def _damage_delete_meta(step_dir):
    shutil.rmtree(step_dir / "meta")


def _damage_flip_checksum(step_dir):
    # Bytes the array reader would accept: only the checksum can tell.
    meta_file = next((step_dir / "meta").rglob("metadata"))
    text = meta_file.read_text()
    import json

    d = json.loads(text)
    d["checksum"] = "0" * 32
    meta_file.write_text(json.dumps(d))


# orbax's async reader can leave an "Event loop is closed" behind after refusing a damaged
# checkpoint; it is orbax's own cleanup, not a lost error of ours.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", [_damage_truncate, _damage_delete_arrays, _damage_delete_meta, _damage_flip_checksum])
def test_damaged_latest_checkpoint_falls_back_to_the_previous(trainer, run, tmp_path, damage):
    states = _save_two(run, tmp_path / "c")
    damage(tmp_path / "c" / "2")
    ckpt = Checkpointer(tmp_path / "c")
    assert ckpt.steps() == [1, 2]
    with pytest.warns(CheckpointWarning, match="checkpoint 2 .* unusable"):
        back = ckpt.restore(trainer.abstract_state())
    assert back.step == 1
    assert_trees_equal(back.state, states[1])
    # Saving step 2 again replaces the damaged copy.
    ckpt.save(states[2], {"run_id": "r"})
    ckpt.wait()
    assert Checkpointer(tmp_path / "c").restore(trainer.abstract_state()).step == 2


def test_unfinished_save_is_invisible(trainer, run, tmp_path):
    states = _save_two(run, tmp_path / "c")
    # What a process killed mid-save leaves: orbax's temporary directory, never renamed.
    shutil.copytree(tmp_path / "c" / "2", tmp_path / "c" / "3.orbax-checkpoint-tmp-1234")
    ckpt = Checkpointer(tmp_path / "c")
    assert ckpt.steps() == [1, 2]
    assert ckpt.restore(trainer.abstract_state()).step == 2
    del states


def test_no_usable_checkpoint_is_a_runtime_failure(trainer, run, tmp_path):
    with pytest.raises(RuntimeFailure, match="no checkpoint in"):
        Checkpointer(tmp_path / "empty").restore(trainer.abstract_state())
    _save_two(run, tmp_path / "c")
    for step in ("1", "2"):
        _damage_delete_meta(tmp_path / "c" / step)
    with pytest.warns(CheckpointWarning), pytest.raises(RuntimeFailure, match="no usable checkpoint"):
        Checkpointer(tmp_path / "c").latest_meta()


def test_find_checkpoint_dir(tmp_path):
    (tmp_path / "root" / "run123").mkdir(parents=True)
    root = tmp_path / "root"
    assert checkpoints.find_checkpoint_dir("run123", root) == (root / "run123").resolve()
    assert checkpoints.find_checkpoint_dir(str(root / "run123"), root) == (root / "run123").resolve()
    with pytest.raises(RuntimeFailure, match="--resume nope"):
        checkpoints.find_checkpoint_dir("nope", root)
