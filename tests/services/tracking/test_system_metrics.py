"""The run's own share of the machine beside the machine-wide system metrics: the driver
and the processes under it, counted as they come and go."""

from __future__ import annotations

import subprocess
import sys

from services.tracking.system_metrics import ProcessMonitor


def sample(monitor: ProcessMonitor) -> dict:
    monitor.collect_metrics()
    try:
        return monitor.aggregate_metrics()
    finally:
        monitor.clear_metrics()


def test_the_run_processes_are_this_process_and_its_children():
    monitor = ProcessMonitor()
    alone = sample(monitor)
    assert alone["run_processes"] >= 1 and alone["run_processes_memory_megabytes"] > 10  # a Python with numpy
    # A child that holds about 200 MB and burns CPU shows up in all three figures.
    child = subprocess.Popen([sys.executable, "-c", "b = bytearray(200 * 2**20)\nwhile True: b[0] = (b[0] + 1) % 256"])
    try:
        import time

        time.sleep(1.0)
        sample(monitor)  # the child's first CPU figure is a baseline
        time.sleep(1.0)
        busy = sample(monitor)
        assert busy["run_processes"] == alone["run_processes"] + 1
        assert busy["run_processes_memory_megabytes"] > alone["run_processes_memory_megabytes"] + 150
        assert busy["run_processes_cpu_percentage"] > 20  # the child's loop (of one core)
    finally:
        child.kill()
        child.wait()
    assert sample(monitor)["run_processes"] == alone["run_processes"]  # gone again
    assert monitor.aggregate_metrics() == {}  # cleared after each sample, as MLflow's collectors
