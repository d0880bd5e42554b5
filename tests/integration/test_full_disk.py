"""A full checkpoint disk, on a real filesystem that fills: a small tmpfs mounted for the
test (tests run as root, so a permissions change would prove nothing).

`groove train` runs as the installed console script with its checkpoint directory on the
tmpfs. Once the checkpoint of step ``FILL_AFTER`` is complete, the test freezes the
process (SIGSTOP), fills the tmpfs with a ballast file to leave less room than one
checkpoint takes, and lets it go on (SIGCONT): the next save is the one that fails,
whatever the machine's load. What docs/cluster.md promises is checked: one line and exit
1, the last good checkpoint intact, the half-written one never listed nor resumed from,
the MLflow run FAILED with the line as its tag; then, the space freed, ``--resume``
completes the run exactly as an uninterrupted one, each metric once per step.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from groove_core.metatrain import trainer_for
from services import config, disk, paths
from services.checkpoints import Checkpointer
from services.cli import main

EVERY = 2  # checkpoint_every
FILL_AFTER = 4  # the disk fills once this step's checkpoint is complete
TMP_SUFFIX = ".orbax-checkpoint-tmp"


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)],
                           capture_output=True, text=True, timeout=30)
        refused = (r.stderr.strip() or f"exit {r.returncode}") if r.returncode else None
    except (OSError, subprocess.SubprocessError) as e:
        refused = str(e)
    if refused:
        msg = (f"FULL-DISK TEST NOT RUN: mounting a tmpfs was refused ({refused}); "
               "it needs root or CAP_SYS_ADMIN")
        print(f"\n*** {msg} ***", file=sys.stderr)
        warnings.warn(msg)
        pytest.skip(msg)
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)  # something still holds it open


def partial_dirs(ckpt: Path) -> list[str]:
    return sorted(p.name for p in ckpt.iterdir() if TMP_SUFFIX in p.name)


def fill(mnt: Path, leave: int) -> Path:
    """A ballast file that leaves about ``leave`` bytes free on ``mnt``."""
    ballast = mnt / "ballast"
    size = shutil.disk_usage(mnt).free - leave
    with open(ballast, "wb") as f:
        block = b"\0" * (1 << 20)
        while size > 0:
            size -= f.write(block[: min(size, len(block))])
    return ballast


def test_full_checkpoint_disk_stops_in_one_line_and_resumes_from_the_last_good_checkpoint(
        ray_cluster, tmp_path, small_disk):
    from mlflow import MlflowClient

    uri = paths.sqlite_uri(tmp_path / "mlflow.db")
    ckpt = small_disk / "ckpt"
    exe = shutil.which("groove") or str(Path(sys.executable).parent / "groove")
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or ""}
    out_path, err_path = tmp_path / "stdout", tmp_path / "stderr"  # off the small disk
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(
            [exe, "train", "--preset", "smoke", "--max-steps", "100000", "-o", f"checkpoint_every={EVERY}",
             "--address", ray_cluster.get_runtime_context().gcs_address, "--tracking-uri", uri,
             "--checkpoint-dir", str(ckpt)], stdout=out, stderr=err, text=True, env=env)
    try:
        deadline = time.monotonic() + 600
        while proc.poll() is None and time.monotonic() < deadline and not (ckpt / str(FILL_AFTER)).is_dir():
            time.sleep(0.02)
        assert proc.poll() is None, err_path.read_text()
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            good = disk.finished_steps(ckpt)
            size = disk.used_bytes(ckpt / str(good[-1]))
            ballast = fill(small_disk, size // 3)
            free = shutil.disk_usage(small_disk).free
            assert free < size
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        code = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out, err = out_path.read_text(), err_path.read_text()

    # One line, exit 1: where, how much is free, the last good step, how to go on.
    assert code == 1, err
    assert "Traceback" not in err and "ERROR" not in err, err
    errors = [line for line in err.splitlines() if line.startswith("groove: error:")]
    assert len(errors) == 1, err
    line = errors[0]
    last = good[-1]
    assert f"checkpoint disk full: {ckpt} has " in line and " free" in line
    assert f"the last good checkpoint is step {last}." in line and f"--resume {ckpt}" in line
    run_id = re.search(r"MLflow run ([0-9a-f]{32})", out).group(1)

    # The failed save left only orbax's temporary directory, which is not a checkpoint.
    partial = partial_dirs(ckpt)
    assert partial, sorted(p.name for p in ckpt.iterdir())
    assert Checkpointer(ckpt).steps() == disk.finished_steps(ckpt) == good

    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.info.status == "FAILED"
    assert run.data.tags["groove.failure"] == line.removeprefix("groove: error: ")
    reached = max(m.step for m in client.get_metric_history(run_id, "meta/loss"))

    # The last good checkpoint holds exactly the state of an uninterrupted run at its step.
    job = config.resolve("smoke")
    trainer = trainer_for(job.global_core())
    want, states = trainer.init(), {}
    for s in range(1, last + 2 * EVERY + 1):
        want, _ = trainer.step(want)
        states[s] = want

    def same(a, b):
        return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    assert same(Checkpointer(ckpt).restore(trainer.abstract_state(), step=last).state, states[last])

    # Space freed, --resume continues from the last good step and completes the run.
    ballast.unlink()
    total = last + 2 * EVERY
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["train", "--resume", str(ckpt), "--max-steps", str(total)]) == 0
    assert f"resumed at meta-step {last}" in buf.getvalue()
    assert partial_dirs(ckpt) == []  # the writer cleared what the failed save left
    got = Checkpointer(ckpt).restore(trainer.abstract_state())
    assert got.step == total and got.meta["run_id"] == run_id and same(got.state, states[total])
    assert client.get_run(run_id).info.status == "FINISHED"
    assert sorted(m.step for m in client.get_metric_history(run_id, "meta/loss")) == list(range(1, total + 1))

    print("full-disk figures:", json.dumps({
        "checkpoint_bytes_on_disk": size, "free_after_ballast_bytes": free, "last_good_step": last,
        "failed_save": partial, "failed_process_reached_step": reached, "steps_redone_on_resume": reached - last,
        "line": line}))
