"""Ray's forwarded node messages reach a driver's output as one line each: the messages as a
Ray 2.60 head and node publish them, and one sent through the real cluster's error channel."""

from __future__ import annotations

import time

from services.runtime import ray_messages

DEAD = ("The node with node id: 3f9a0c1d2e4b5a6978877665544332211 and address: 10.200.0.12 and node name: "
        "10.200.0.12 has been marked dead because the detector has missed too many heartbeats from it. This can "
        "happen when a \t(1) raylet crashes unexpectedly (OOM, etc.) \n(2) raylet has lagging heartbeats due to slow "
        "network or busy workload.")
TERMINATED = """Raylet is terminated. Termination is unexpected. Possible reasons include: (1) SIGKILL by the user \
or system OOM killer, (2) Invalid memory access from Raylet causing SIGSEGV or SIGBUS, (3) Other termination \
signals. Last 20 lines of the Raylet logs:
    [2026-12-21 06:41:02,120 I 4121 4121] (raylet) node_manager.cc:1040: [NodeManager] heartbeat lost
    [2026-12-21 06:41:02,120 C 4121 4121] (raylet) node_manager.cc:1071: Check failed: false [NodeManager] Raylet \
3f9a0c1d2e was marked dead by the GCS; exiting.
    *** StackTrace Information ***
    /venv/lib/python3.11/site-packages/ray/core/src/ray/raylet/raylet(+0xf1c2ba) [0x55d0c1f1c2ba]
    /venv/lib/python3.11/site-packages/ray/core/src/ray/raylet/raylet(+0xf1b8e4) [0x55d0c1f1b8e4]
"""


def test_a_dead_node_and_a_raylets_dump_are_one_line_each_naming_the_node_and_the_cause():
    line = ray_messages.condense(DEAD)
    assert line == "node 10.200.0.12 (id 3f9a0c1d2e4b) was marked dead: the head missed its heartbeats"
    line = ray_messages.condense(TERMINATED, node_of=lambda i: "node 10.200.0.12" if "3f9a0c1d2e".startswith(i) else None)
    assert line.startswith("the raylet of node 10.200.0.12 ended: Check failed: false [NodeManager] Raylet 3f9a")
    assert "\n" not in line and "0x55d0" not in line and "StackTrace" not in line
    assert ray_messages.condense("something else\n  *** StackTrace Information ***\n  /x.so(+0x1) [0x2]") == \
        "something else"


def test_a_message_through_the_clusters_error_channel_prints_one_line_and_keeps_the_whole(ray_cluster, capsys):
    import ray._private.utils as utils
    import ray._private.worker as worker

    from services.runtime.cluster import connect_ray

    assert connect_ray(None) is False  # the session's cluster: the hook goes on all the same
    assert getattr(worker.print_to_stdstream, "_groove", False)  # Ray's hook is still where it was
    utils.publish_error_to_driver("raylet_died", TERMINATED, gcs_client=worker.global_worker.gcs_client)
    out = ""
    deadline = time.monotonic() + 30
    while "groove: Ray:" not in out and time.monotonic() < deadline:
        time.sleep(0.2)
        out += capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "groove: Ray:" in ln]
    assert len(lines) == 1, out
    assert "ended: Check failed" in lines[0] and "StackTrace" not in out and "0x55d0" not in out
    kept = lines[0].split("(the whole message: ")[1].rstrip(")")
    assert "StackTrace Information" in open(kept).read()
