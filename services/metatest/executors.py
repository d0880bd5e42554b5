"""Running a plan: in this process, or as Ray tasks (GPU fractions where GPUs exist), waiting
or not (`submit_metatest` for the periodic meta-test during training)."""

from __future__ import annotations

from typing import Any, Callable

import jax
import ray

from groove_core.evaluation.suites import EnvOutcome
from services.metatest.baseline_cache import BaselineCache
from services.metatest.plan import (
    DEFAULT_GPU_FRACTION,
    Plan,
    SuiteRequest,
    Task,
    merge_outcomes,
    outcome_records,
    plan,
    ray_task_body,
    run_task,
    summarize_baseline,
)
from services.metatest.results import suite_result
from services.runtime.errors import RuntimeFailure

# -- executors ---------------------------------------------------------------------------


class InProcessExecutor:
    """Runs tasks one after another in this process (debugging, tests, the Python API)."""

    def map(self, tasks: list[Task], eta, on_done: Callable[[Task], None] | None = None) -> list[EnvOutcome]:
        out = []
        for task in tasks:
            out.append(run_task(task, eta))
            if on_done is not None:
                on_done(task)
        return out


class RayExecutor:
    """One Ray task per `Task` on the connected cluster; η goes to the object store once."""

    def __init__(self, gpu_fraction: float | None = None, num_cpus: float = 1.0):
        if not ray.is_initialized():
            raise RuntimeError("connect to Ray (ray.init) before making a RayExecutor")
        gpus = float(ray.cluster_resources().get("GPU", 0))
        self.gpu_fraction = (gpu_fraction or DEFAULT_GPU_FRACTION) if gpus > 0 else 0.0
        self.num_cpus = num_cpus
        self._remote = ray.remote(ray_task_body)

    def submit(self, tasks: list[Task], eta) -> list:
        eta_ref = ray.put(jax.device_get(eta))
        options: dict[str, Any] = {"num_cpus": self.num_cpus, "max_retries": 1}
        if self.gpu_fraction:
            # JAX would otherwise take 75 % of the GPU in each of the processes sharing it.
            share = max(0.05, 0.9 * self.gpu_fraction)
            options.update(num_gpus=self.gpu_fraction,
                           runtime_env={"env_vars": {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{share:.2f}"}})
        return [self._remote.options(**options).remote(t, eta_ref if t.uses_eta else None) for t in tasks]

    def map(self, tasks: list[Task], eta, on_done: Callable[[Task], None] | None = None) -> list[EnvOutcome]:
        refs = self.submit(tasks, eta)
        index = {ref: i for i, ref in enumerate(refs)}
        out: list[EnvOutcome | None] = [None] * len(refs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            i = index[done[0]]
            out[i] = _get(done[0], tasks[i])
            if on_done is not None:
                on_done(tasks[i])
        return out  # type: ignore[return-value]


def _get(ref, task: Task) -> EnvOutcome:
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as e:
        cause = getattr(e, "cause", None) or e
        text = " ".join(str(cause).split())[:240]
        raise RuntimeFailure(f"meta-test task {task.suite}/{task.env} seeds {list(task.seeds)} failed: {text}") from None

# -- running -------------------------------------------------------------------------------


def run_metatest(requests: list[SuiteRequest], rule, eta, executor, cache: BaselineCache, *,
                 seeds_per_task: int = 1, on_done: Callable[[Task], None] | None = None,
                 info: dict | None = None, reps: int = 2000) -> dict[str, dict]:
    """Every request's result (see `suite_result`), keyed by suite; all tasks at once."""
    p = plan(requests, rule, cache, seeds_per_task)
    tasks = p.rule_tasks + p.baseline_tasks
    outcomes = executor.map(tasks, eta, on_done)
    return _finish(requests, p, tasks, outcomes, cache, info or {}, reps)


def _finish(requests, p: Plan, tasks, outcomes, cache, info, reps) -> dict[str, dict]:
    by_env: dict[tuple, list[EnvOutcome]] = {}
    fresh: dict[tuple, dict[int, dict]] = {}
    for task, out in zip(tasks, outcomes):
        if task.uses_eta:
            by_env.setdefault((task.suite, task.env), []).append(out)
        else:
            fresh.setdefault((task.suite, task.env), {}).update(outcome_records(out, task.seeds))
    for key, records in fresh.items():
        cache.store(p.keys[key], records)
    results = {}
    for req in requests:
        merged = {env: merge_outcomes(by_env[req.suite, env]) for env in req.envs}
        baselines = {
            env: summarize_baseline({**p.cached.get((req.suite, env), {}), **fresh.get((req.suite, env), {})})
            for env in req.envs
            if (req.suite, env) in p.keys
        }
        results[req.suite] = suite_result(req, merged, baselines, reps=reps, **info)
    return results


class PendingMetatest:
    """A meta-test submitted to Ray and not waited for (`submit_metatest`)."""

    def __init__(self, requests, p, tasks, refs, cache, info, reps):
        self._args = (requests, p, tasks, refs, cache, info, reps)

    def ready(self) -> bool:
        refs = self._args[3]
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        return len(done) == len(refs)

    def result(self) -> dict[str, dict]:
        requests, p, tasks, refs, cache, info, reps = self._args
        outcomes = [_get(r, t) for r, t in zip(refs, tasks)]
        return _finish(requests, p, tasks, outcomes, cache, info, reps)


def submit_metatest(requests: list[SuiteRequest], rule, eta, executor: RayExecutor, cache: BaselineCache, *,
                    seeds_per_task: int = 1, info: dict | None = None, reps: int = 1000) -> PendingMetatest:
    p = plan(requests, rule, cache, seeds_per_task)
    tasks = p.rule_tasks + p.baseline_tasks
    return PendingMetatest(requests, p, tasks, executor.submit(tasks, eta), cache, info or {}, reps)
