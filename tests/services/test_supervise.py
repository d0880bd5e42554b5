"""deploy/ray/supervise.py with a stand-in node: a process that, the first time, dies as a
raylet does when its head has declared it dead (a C++ check failure and a stack dump), and
the second time runs until it is stopped. The real node (``ray start --block`` in a
namespace) is supervised in tests/integration/test_netns_cluster.py."""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "ray" / "supervise.py"
_spec = importlib.util.spec_from_file_location("supervise", SCRIPT)
supervise = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(supervise)

DUMP = """[2026-12-21 06:41:02,120 C 4121 4121] (raylet) node_manager.cc:1071: Check failed: false \
[NodeManager] Raylet 3f9a was marked dead by the GCS; exiting.
*** StackTrace Information ***
/venv/lib/python3.11/site-packages/ray/core/src/ray/raylet/raylet(+0xf1c2ba) [0x55d0c1f1c2ba]
/venv/lib/python3.11/site-packages/ray/core/src/ray/raylet/raylet(+0xf1b8e4) [0x55d0c1f1b8e4]
Some Ray subprocesses exited unexpectedly:
  raylet [exit code=1]
"""

STAND_IN = f"""
import pathlib, sys, time
marker = pathlib.Path(sys.argv[1])
if not marker.exists():
    marker.write_text("ran")
    sys.stdout.write({DUMP!r})
    sys.exit(1)
print("node up again", flush=True)
time.sleep(600)
"""


def test_a_node_that_dies_is_said_in_one_line_and_started_again_then_stopped_by_sigterm(tmp_path):
    log, marker = tmp_path / "node.log", tmp_path / "ran-once"
    proc = subprocess.Popen([sys.executable, str(SCRIPT), "--log", str(log), "--backoff", "0.5", "--",
                             sys.executable, "-c", STAND_IN, str(marker)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while "node up again" not in (log.read_text() if log.exists() else "") and time.monotonic() < deadline:
        assert proc.poll() is None
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and err == ""
    lines = out.splitlines()
    assert len(lines) == 4, out  # started, ended, started, stopped: one line each
    ended = lines[1]
    assert "the node ended (status 1)" in ended and "marked dead by the GCS" in ended and str(log) in ended
    assert "StackTrace" not in out and "0x55d0c1f1c2ba" not in out  # the dump is in the log, not the console
    assert "StackTrace" in log.read_text() and "stopped the node" in lines[3]


def test_cause_prefers_the_line_that_says_why():
    assert supervise.cause(DUMP).startswith("node_manager.cc:1071: Check failed: false [NodeManager] Raylet 3f9a was")
    # `ray start --block` when a cut server's link came back (Ray 2.60): its first line as seen in
    # tests/integration/test_netns_cluster.py, the second (the indented process list) as Ray's CLI logger writes it.
    seen = ("2026-12-21 06:51:15,250\tERR scripts.py:1307 -- \x1b[31mSome Ray subprocesses exited unexpectedly:"
            "\x1b[39m\n2026-12-21 06:51:15,251\tERR scripts.py:1310 -- \x1b[31m  raylet\x1b[39m [exit code=1]\n")
    assert supervise.cause(seen) == "Some Ray subprocesses exited unexpectedly: raylet [exit code=1]"
    # The raylet's own line, echoed by `ray start` under its prefix (seen in the same test):
    echoed = ("2026-12-21 08:01:24,010\tERR scripts.py:122 -- \x1b[31m[2026-12-21 08:01:23,818 C 10101 10101] "
              "(raylet) node_manager.cc:971: [Timeout] Exiting because this node manager has mistakenly been marked "
              "as dead by the GCS: GCS failed to check the health of this node for 5 times.\x1b[39m")
    assert supervise.cause(echoed).startswith("node_manager.cc:971: [Timeout] Exiting because this node manager")
    assert supervise.cause("nothing to see\n") == ""


def test_a_missing_command_is_one_line_and_status_2(capsys):
    with pytest.raises(SystemExit) as stopped:
        supervise.main(["--log", "x.log"])
    assert stopped.value.code == 2 and "give the node's command after --" in capsys.readouterr().err


def test_a_command_that_cannot_start_is_one_line_and_status_1(tmp_path, capsys):
    assert supervise.main(["--log", str(tmp_path / "n.log"), "--", str(tmp_path / "no-such-ray")]) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "no-such-ray" in err
