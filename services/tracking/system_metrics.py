"""CPU, memory and (where NVML finds one) GPU use of the driver's machine, as MLflow system
metrics (``system/…``, what the UI's system-metrics view shows), and beside them the share
that is this run's own: the driver and every process under it (`ProcessMonitor`: with the
embedded Ray, its raylet and the run's actors too), so that a researcher sharing a machine
does not read other jobs' memory as a leak.

MLflow's own `SystemMetricsMonitor` sends through a client of its own and gives up for
the rest of the run at the first failed call, so an MLflow outage would end the series.
Here MLflow's collectors (`CPUMonitor`, `GPUMonitor`) take the samples and the run's
`Tracker` carries them, spooled and retried like every other metric. Their step is a
sample counter, every ``interval_s`` seconds from the first at start: system metrics
are time series, not meta-step series.
"""

from __future__ import annotations

import threading

import psutil
from mlflow.system_metrics.metrics.cpu_monitor import CPUMonitor


class ProcessMonitor:
    """This process and its descendants, in MLflow's collector shape (``collect_metrics``,
    ``aggregate_metrics``, ``clear_metrics``): their resident memory, CPU (percent of one
    core, summed, since the last sample) and count."""

    def __init__(self, pid: int | None = None):
        self.root = psutil.Process(pid)
        self._seen: dict = {}  # pid -> psutil.Process, so each CPU figure is since its last sample
        self._sample: dict[str, float] = {}

    def _tree(self) -> list:
        try:
            procs = [self.root, *self.root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return []
        # The same Process objects as last time: cpu_percent() measures from their previous call.
        tree = [self._seen.get(p.pid, p) for p in procs]
        self._seen = {p.pid: p for p in tree}
        return tree

    def collect_metrics(self) -> None:
        rss = cpu = 0.0
        count = 0
        for p in self._tree():
            try:
                rss += p.memory_info().rss
                cpu += p.cpu_percent(None)
                count += 1
            except (psutil.NoSuchProcess, psutil.AccessDenied):  # ended between the listing and now
                continue
        self._sample = {"run_processes_memory_megabytes": rss / 2**20, "run_processes_cpu_percentage": cpu,
                        "run_processes": float(count)}

    def aggregate_metrics(self) -> dict[str, float]:
        return dict(self._sample)

    def clear_metrics(self) -> None:
        self._sample = {}


class SystemMetrics:
    def __init__(self, tracker, interval_s: float, first_step: int = 0):
        self.tracker, self.interval_s, self.step = tracker, interval_s, first_step
        self.monitors = [CPUMonitor(), ProcessMonitor()]
        try:
            from mlflow.system_metrics.metrics.gpu_monitor import GPUMonitor

            self.monitors.append(GPUMonitor())
        except Exception:  # no nvidia-ml-py (the cuda extra brings it), or no GPU: CPU and memory only
            pass
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="groove-system-metrics", daemon=True)
        self._thread.start()

    @property
    def gpu(self) -> bool:
        return len(self.monitors) > 2

    def _loop(self) -> None:
        while True:
            self.sample()
            if self._stop.wait(self.interval_s):
                return

    def sample(self) -> None:
        metrics = {}
        for m in self.monitors:
            try:
                m.collect_metrics()
                metrics.update(m.aggregate_metrics())
            finally:
                m.clear_metrics()
        self.tracker.log_metrics({f"system/{k}": v for k, v in metrics.items()}, self.step)
        self.step += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def next_step(logged: dict[str, set[int]] | None) -> int:
    """Where a resumed run's system series goes on: after the samples the store has."""
    steps = [max(s) for k, s in (logged or {}).items() if k.startswith("system/") and s]
    return max(steps) + 1 if steps else 0
