"""`services.runtime.disk`: a full disk recognised in the shapes orbax and tensorstore raise it,
the one line, and the noise of a failed save kept off stderr. The full-disk run itself
(a real tmpfs filling up under `groove train`) is tests/integration/test_full_disk.py."""

from __future__ import annotations

import asyncio
import errno
import logging
import sys
import threading

import pytest

from services.runtime import disk

# What tensorstore raised when a tmpfs filled under an orbax save (the test's path).
TENSORSTORE = ('RESOURCE_EXHAUSTED: Error writing local file "/mnt/ckpt/4.orbax-checkpoint-tmp/state.orbax-checkpoint-tmp'
               '/_sharding": Failed to write 717 bytes to file 14: No space left on device [os_error_code=\'28\']')


def chained(outer: BaseException, inner: BaseException) -> BaseException:
    try:
        try:
            raise inner
        except BaseException:
            raise outer
    except BaseException as e:
        return e


@pytest.mark.parametrize("error", [
    OSError(errno.ENOSPC, "No space left on device"),
    OSError(errno.EDQUOT, "Disk quota exceeded"),
    ValueError(TENSORSTORE),
    chained(RuntimeError("save failed"), OSError(errno.ENOSPC, "No space left on device")),
])
def test_a_full_disk_is_recognised_in_every_shape_it_arrives_in(error):
    assert disk.is_full(error)


@pytest.mark.parametrize("error", [None, OSError(errno.EACCES, "Permission denied"), ValueError("RESOURCE_EXHAUSTED: out of memory"),
                                   chained(RuntimeError("x"), KeyError("y"))])
def test_other_failures_are_not_a_full_disk(error):
    assert not disk.is_full(error)


def test_the_line_names_the_directory_its_free_space_the_checkpoint_size_and_the_last_good_step(tmp_path):
    (tmp_path / "2" / "state").mkdir(parents=True)
    (tmp_path / "2" / "state" / "x").write_bytes(b"\1" * 10_000)
    (tmp_path / "4").mkdir()
    (tmp_path / "4" / "x").write_bytes(b"\1" * 20_000)
    (tmp_path / "6.orbax-checkpoint-tmp").mkdir()  # the failed save: not a checkpoint
    assert disk.finished_steps(tmp_path) == [2, 4]
    line = disk.failure_line(tmp_path, f"groove train --resume {tmp_path}")
    assert line.startswith(f"checkpoint disk full: {tmp_path} has ") and " free, a checkpoint takes " in line
    assert "the last good checkpoint is step 4." in line and line.endswith(f"--resume {tmp_path}")
    assert "\n" not in line


def test_without_a_checkpoint_the_line_says_to_start_again(tmp_path):
    line = disk.failure_line(tmp_path, "groove train --resume x")
    assert "before its first checkpoint" in line and "--resume" not in line


def test_orbax_and_asyncio_logs_of_a_full_disk_are_dropped_and_others_kept(caplog):
    disk.quiet_orbax_when_full()
    disk.quiet_orbax_when_full()  # once per process, however often it is called
    assert sum(isinstance(f, disk.QuietWhenFull) for f in logging.getLogger("absl").filters) == 1
    with caplog.at_level(logging.INFO):
        try:
            raise ValueError(TENSORSTORE)
        except ValueError:
            logging.getLogger("absl").exception("_SignalingThread.run() raised an exception: %s", "...")
            logging.getLogger("asyncio").error("Task exception was never retrieved", exc_info=True)
        logging.getLogger("absl").error("something else went wrong")
    assert [r.getMessage() for r in caplog.records] == ["something else went wrong"]


def test_tensorstore_callbacks_into_a_closed_loop_stay_quiet_and_other_unraisables_pass():
    """The real thing: a tensorstore future awaited on a loop that is closed before it
    completes, as orbax does when one write of a save fails."""
    ts = pytest.importorskip("tensorstore")
    seen = []
    previous = sys.unraisablehook
    sys.unraisablehook = seen.append
    try:
        disk.quiet_orbax_when_full()
        promise, future = ts.Promise.new()
        loop = asyncio.new_event_loop()

        async def wait():
            await future

        task = loop.create_task(wait())
        loop.run_until_complete(asyncio.sleep(0.01))
        loop.close()
        t = threading.Thread(target=lambda: promise.set_result(1))
        t.start()
        t.join()
        assert seen == []

        class Unraisable:
            exc_value, object = RuntimeError("something else"), None

        sys.unraisablehook(Unraisable)
        assert [u.exc_value for u in seen] == [Unraisable.exc_value]
        del task
    finally:
        sys.unraisablehook = previous
