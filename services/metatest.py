"""Meta-testing as a service: one Ray task per (environment, seed group), cached A2C
normalisers, the result JSON, plots, and an MLflow run.

    requests = [SuiteRequest("minatar", envs, seeds=16, budget=...)]
    results = run_metatest(requests, rule, eta, RayExecutor(), BaselineCache())

A task trains fresh agents on one environment for a group of seeds (``seeds_per_task``,
default 1: one task per (environment, seed), as many tasks as a cluster can spread);
the seeds of a group are vmapped inside one jit. Keys depend only on (suite,
environment, seed), so the grouping never changes a result. Where the cluster has GPUs
every task asks for a fraction of one (`RayExecutor.gpu_fraction`) and JAX in the
worker is told to take only that fraction of the GPU's memory.

The A2C normalisers are tasks too, but only for the (environment, seed) pairs the
on-disk `BaselineCache` lacks; they run alongside the rule's tasks.

`submit_metatest` starts the same work without waiting (for the coordinator's periodic
meta-test during training): poll ``ready()``, then ``result()``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from groove_core.evaluation import stats, suites
from groove_core.evaluation.suites import Baseline, Budget, EnvOutcome
from services.baseline_cache import BaselineCache, as_array, baseline_key
from services.errors import RuntimeFailure

AGGREGATE_KEYS = ("iqm", "iqm_ci", "mean", "mean_ci", "median", "optimality_gap", "optimality_gap_ci")
DEFAULT_GPU_FRACTION = 0.25
PROFILE_TAUS = np.linspace(0.0, 2.0, 41)


@dataclasses.dataclass(frozen=True)
class SuiteRequest:
    suite: str
    envs: tuple[str, ...]
    seeds: int
    budget: Budget  # updates None: each environment's default
    baseline_seeds: int
    env_options: tuple = ()  # (key, value) pairs for AtariVecEnv (tests shorten episodes)
    # The distribution Grid-World level sets (heldout_NNN, validation_NNN) are drawn from;
    # None: the public code's (`suites.HELDOUT_DIST`). A run's validation set uses its own.
    level_dist: Any = None

    def updates(self, env: str) -> int:
        return self.budget.updates or suites.default_updates(self.suite, env, self.level_dist)


@dataclasses.dataclass(frozen=True)
class Task:
    """One piece of work: fresh agents of ``seeds`` trained by ``rule`` on ``env``."""

    suite: str
    env: str
    seeds: tuple[int, ...]
    rule: Any  # the rule as the suite's agents use it (`suites.rule_for` / `baseline_rule`)
    budget: Budget  # with the environment's own number of updates filled in
    role: int  # suites.ROLE_RULE (uses η) or suites.ROLE_BASELINE (A2C)
    env_options: tuple = ()
    level_dist: Any = None

    @property
    def uses_eta(self) -> bool:
        return self.role == suites.ROLE_RULE


def run_task(task: Task, eta) -> EnvOutcome:
    return suites.train_env(task.suite, task.env, task.seeds, task.rule, eta if task.uses_eta else None,
                            task.budget, task.role, dict(task.env_options) or None, task.level_dist)


def _ray_task_body(task: Task, eta) -> EnvOutcome:
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR") and not jax.config.jax_compilation_cache_dir:
        from services import paths

        jax.config.update("jax_compilation_cache_dir", str(paths.groove_home() / "jax_cache"))
    return run_task(task, eta)


# -- where η comes from -------------------------------------------------------------------

# Curriculum score -> the method's name in reports (GROOVE is LPG with algorithmic regret).
METHOD_NAMES = {"algorithmic_regret": "groove", "uniform": "lpg"}


@dataclasses.dataclass
class Source:
    rule: Any  # LPGRule
    eta: Any
    method: str
    seed: int | None = None  # the meta-training seed (what `--untrained` draws η from)
    run_id: str | None = None
    tracking_uri: str | None = None
    experiment: str | None = None
    step: int | None = None
    checkpoint: str | None = None

    def describe(self) -> dict:
        return {k: getattr(self, k) for k in ("method", "seed", "run_id", "step", "checkpoint")}

    def untrained(self) -> "Source":
        """The η this run started from: the baseline every trained η is compared against."""
        from groove_core.portable import untrained_eta

        if self.seed is None:
            raise ValueError("the source records no meta-training seed to draw an untrained η from")
        return dataclasses.replace(self, eta=untrained_eta(self.rule, self.seed), method="untrained", step=0)


def load_checkpoint(directory: str | Path, which: str | int = "latest") -> Source:
    """η (and the rule it drives) from a training run's checkpoint: ``"latest"`` (the
    newest intact one), ``"best"`` (the best on the run's validation set; the latest
    when none was validated) or a meta-step."""
    from services import checkpoints, config

    ckpt = checkpoints.Checkpointer(directory)
    meta = ckpt.latest_meta()
    job = config.from_dict(meta["config"])
    abstract = checkpoints.abstract_state(job)
    if which == "latest":
        restored = ckpt.restore(abstract)
    else:
        restored = ckpt.restore(abstract, step=ckpt.select(which))
    return Source(
        rule=job.lpg,
        eta=restored.state.eta,
        method=METHOD_NAMES.get(job.curriculum.score, job.curriculum.score),
        seed=job.seed,
        run_id=meta.get("run_id"),
        tracking_uri=meta.get("tracking_uri"),
        experiment=meta.get("experiment"),
        step=restored.step,
        checkpoint=str(Path(directory).resolve()),
    )


def load_eta_file(path: str | Path) -> Source:
    """η from a `groove export-eta` file."""
    from groove_core.portable import load_eta, read_eta_file

    rule, eta = load_eta(path)
    src = read_eta_file(path)[0].get("source", {})
    return Source(rule=rule, eta=eta, method=src.get("method") or "lpg", seed=src.get("seed"),
                  run_id=src.get("run_id"), tracking_uri=src.get("tracking_uri"),
                  experiment=src.get("experiment"), step=src.get("step"), checkpoint=str(Path(path).resolve()))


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
        import ray

        if not ray.is_initialized():
            raise RuntimeError("connect to Ray (ray.init) before making a RayExecutor")
        gpus = float(ray.cluster_resources().get("GPU", 0))
        self.gpu_fraction = (gpu_fraction or DEFAULT_GPU_FRACTION) if gpus > 0 else 0.0
        self.num_cpus = num_cpus
        self._remote = ray.remote(_ray_task_body)

    def submit(self, tasks: list[Task], eta) -> list:
        import jax
        import ray

        eta_ref = ray.put(jax.device_get(eta))
        options: dict[str, Any] = {"num_cpus": self.num_cpus, "max_retries": 1}
        if self.gpu_fraction:
            # JAX would otherwise take 75 % of the GPU in each of the processes sharing it.
            share = max(0.05, 0.9 * self.gpu_fraction)
            options.update(num_gpus=self.gpu_fraction,
                           runtime_env={"env_vars": {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{share:.2f}"}})
        return [self._remote.options(**options).remote(t, eta_ref if t.uses_eta else None) for t in tasks]

    def map(self, tasks: list[Task], eta, on_done: Callable[[Task], None] | None = None) -> list[EnvOutcome]:
        import ray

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
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayError as e:
        cause = getattr(e, "cause", None) or e
        text = " ".join(str(cause).split())[:240]
        raise RuntimeFailure(f"meta-test task {task.suite}/{task.env} seeds {list(task.seeds)} failed: {text}") from None


# -- planning ------------------------------------------------------------------------------


def _groups(seeds: Iterable[int], size: int) -> list[tuple[int, ...]]:
    seeds = list(seeds)
    return [tuple(seeds[i : i + size]) for i in range(0, len(seeds), max(1, size))]


def _env_identity(suite: str, env: str, level_dist=None):
    if suite == "atari":
        return None, f"atari:{env}"
    e, params = suites.env_and_params(suite, env, level_dist)
    return params, repr(e)


@dataclasses.dataclass
class _Plan:
    rule_tasks: list[Task]
    baseline_tasks: list[Task]
    keys: dict  # (suite, env) -> BaselineKey
    cached: dict  # (suite, env) -> {seed: record}


def plan(requests: list[SuiteRequest], rule, cache: BaselineCache, seeds_per_task: int = 1) -> _Plan:
    p = _Plan([], [], {}, {})
    for req in requests:
        spec = suites.get_suite(req.suite)
        learned = suites.rule_for(req.suite, rule)
        for env in req.envs:
            budget = dataclasses.replace(req.budget, updates=req.updates(env))
            for group in _groups(range(req.seeds), seeds_per_task):
                p.rule_tasks.append(Task(req.suite, env, group, learned, budget, suites.ROLE_RULE, req.env_options,
                                         req.level_dist))
            if spec.normalizer != "a2c":
                continue
            a2c = suites.baseline_rule(req.suite)
            params, env_repr = _env_identity(req.suite, env, req.level_dist)
            key = baseline_key(req.suite, env, budget, budget.updates, a2c, params, env_repr)
            have = cache.lookup(key, range(req.baseline_seeds))
            p.keys[req.suite, env], p.cached[req.suite, env] = key, have
            missing = [s for s in range(req.baseline_seeds) if s not in have]
            for group in _groups(missing, seeds_per_task):
                p.baseline_tasks.append(Task(req.suite, env, group, a2c, budget, suites.ROLE_BASELINE, req.env_options,
                                             req.level_dist))
    return p


def _records(outcome: EnvOutcome, seeds) -> dict[int, dict]:
    return {
        s: {"return": outcome.returns[i], "random_return": outcome.random_returns[i], "curve": outcome.curves[i]}
        for i, s in enumerate(seeds)
    }


def _merge(outcomes: list[EnvOutcome]) -> EnvOutcome:
    return EnvOutcome(
        returns=np.concatenate([o.returns for o in outcomes]),
        random_returns=np.concatenate([o.random_returns for o in outcomes]),
        curves=np.concatenate([o.curves for o in outcomes]),
        updates=outcomes[0].updates,
        env_steps=outcomes[0].env_steps,
    )


def summarize_baseline(records: dict[int, dict]) -> Baseline:
    """A2C's return (mean over seeds) and the random policy's (mean over the same runs)."""
    rets = np.array([as_array(r["return"])[0] for r in records.values()], np.float64)
    rand = np.array([as_array(r["random_return"])[0] for r in records.values()], np.float64)
    return Baseline(a2c_return=float(np.mean(rets)), random_return=float(np.mean(rand)))


# -- running -------------------------------------------------------------------------------


def run_metatest(requests: list[SuiteRequest], rule, eta, executor, cache: BaselineCache, *,
                 seeds_per_task: int = 1, on_done: Callable[[Task], None] | None = None,
                 info: dict | None = None, reps: int = 2000) -> dict[str, dict]:
    """Every request's result (see `suite_result`), keyed by suite; all tasks at once."""
    p = plan(requests, rule, cache, seeds_per_task)
    tasks = p.rule_tasks + p.baseline_tasks
    outcomes = executor.map(tasks, eta, on_done)
    return _finish(requests, p, tasks, outcomes, cache, info or {}, reps)


def _finish(requests, p: _Plan, tasks, outcomes, cache, info, reps) -> dict[str, dict]:
    by_env: dict[tuple, list[EnvOutcome]] = {}
    fresh: dict[tuple, dict[int, dict]] = {}
    for task, out in zip(tasks, outcomes):
        if task.uses_eta:
            by_env.setdefault((task.suite, task.env), []).append(out)
        else:
            fresh.setdefault((task.suite, task.env), {}).update(_records(out, task.seeds))
    for key, records in fresh.items():
        cache.store(p.keys[key], records)
    results = {}
    for req in requests:
        merged = {env: _merge(by_env[req.suite, env]) for env in req.envs}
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
        import ray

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


# -- the result -------------------------------------------------------------------------------


def _nanmean_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    count = np.isfinite(x).sum(axis=0)
    total = np.where(np.isfinite(x), x, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def suite_result(req: SuiteRequest, outcomes: dict[str, EnvOutcome], baselines: dict[str, Baseline], *,
                 checkpoint: str | None = None, method: str = "lpg", source: dict | None = None,
                 reps: int = 2000) -> dict:
    """The JSON of one suite: per environment the seeds' returns, normalised scores and the
    mean learning curve; the aggregate (IQM, mean, median, optimality gap, 95 % stratified
    bootstrap CIs over seeds and environments). Environments that cannot be normalised
    (A2C not better than random) are listed in ``dropped_envs`` and left out of it."""
    spec = suites.get_suite(req.suite)
    envs, scores = {}, {}
    for name in req.envs:
        o = outcomes[name]
        b = baselines.get(name)
        norm = suites.normalize(req.suite, name, o.returns, b)
        scores[name] = norm
        points = o.curves.shape[1]
        entry = {
            "returns": o.returns.tolist(),
            "normalized": norm.tolist(),
            "curve": _nanmean_rows(o.curves).tolist(),
            "curve_updates": [int(round((i + 1) * o.updates / points)) for i in range(points)],
            "updates": o.updates,
        }
        if b is not None:
            entry["a2c_return"], entry["random_return"] = b.a2c_return, b.random_return
        envs[name] = entry
    matrix = np.stack([scores[n] for n in req.envs], axis=1)  # [seeds, envs]
    agg = stats.aggregate(matrix, reps=reps)
    kept = ~np.any(np.isnan(matrix), axis=0)
    result = {
        "suite": req.suite,
        "checkpoint": checkpoint,
        "method": method,
        "envs": envs,
        "aggregate": {k: agg[k] for k in AGGREGATE_KEYS},
        "normalizer": spec.normalizer,
        "seeds": req.seeds,
        "updates": req.budget.updates,
        "num_envs": req.budget.num_envs,
        "rollout_len": req.budget.rollout_len,
        "eval_episodes": req.budget.eval_episodes,
        "baseline_seeds": req.baseline_seeds if spec.normalizer == "a2c" else 0,
        "num_tasks": agg["num_tasks"],
        "dropped_envs": [n for n, k in zip(req.envs, kept) if not k],
        "source": source or {},
    }
    if req.suite == "gridworld":
        result["fraction_below_75"] = suites.fraction_below(scores, 0.75)
        spread = suites.layout_spread(scores)
        if spread:
            result["handcrafted_layouts"] = spread
    if kept.any():
        profile, ci = stats.performance_profile(matrix, PROFILE_TAUS, reps=min(reps, 500))
        result["performance_profile"] = {"taus": PROFILE_TAUS.tolist(), "profile": np.asarray(profile).tolist(),
                                         "ci": np.asarray(ci).tolist()}
    return json_safe(result)


def json_safe(x):
    """NaN and ±inf become null (JSON has no NaN); numpy scalars become Python numbers."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    return x


def score_matrix(result: dict, envs: list[str] | None = None) -> np.ndarray:
    """``[seeds, envs]`` normalised scores of a result (null → NaN)."""
    names = envs if envs is not None else list(result["envs"])
    cols = [as_array(result["envs"][n]["normalized"]) for n in names]
    return np.stack(cols, axis=1)


def write_json(path: str | Path, payload: dict) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    tmp.replace(path)


# -- presentation -------------------------------------------------------------------------------


def _fmt(v, width=8) -> str:
    return f"{v:{width}.3f}" if v is not None and math.isfinite(v) else f"{'—':>{width}}"


def format_table(result: dict) -> str:
    """Per environment: mean return over seeds (± standard error), the normaliser and the
    mean normalised score; then the aggregate with its confidence intervals."""
    a2c = result["normalizer"] == "a2c"
    width = max(12, *(len(n) for n in result["envs"]))
    head = f"{'env':<{width}} {'return':>8} {'± se':>7} {'A2C' if a2c else 'random':>8} {'score':>8}"
    lines = [f"{result['suite']} — {result['method']} ({result['seeds']} seeds, "
             f"{'A2C' if a2c else 'human'}-normalised)", head, "-" * len(head)]
    for name, e in result["envs"].items():
        r = as_array(e["returns"])
        se = float(np.std(r, ddof=1) / np.sqrt(r.size)) if r.size > 1 else float("nan")
        if a2c:
            ref = e.get("a2c_return")
        else:
            from groove_core.envs.atari_scores import reference_scores

            ref = reference_scores()[name].random
        norm = as_array(e["normalized"])
        score = float(np.mean(norm)) if np.all(np.isfinite(norm)) else None
        lines.append(f"{name:<{width}} {_fmt(float(np.mean(r)))} {_fmt(se, 7)} {_fmt(ref)} {_fmt(score)}")
    agg = result["aggregate"]
    lines.append("-" * len(head))
    for k in ("iqm", "mean", "median", "optimality_gap"):
        ci = agg.get(k + "_ci")
        ci_text = f"  95% CI [{_fmt(ci[0], 0)}, {_fmt(ci[1], 0)}]" if ci else ""
        lines.append(f"{k:<15} {_fmt(agg[k], 0)}{ci_text}")
    lines.append(f"tasks: {result['num_tasks']} of {len(result['envs'])}"
                 + (f" (not normalisable: {', '.join(result['dropped_envs'])})" if result["dropped_envs"] else ""))
    if "fraction_below_75" in result:
        f = result["fraction_below_75"]
        lines.append(f"levels under 75% of A2C: {f['count']} of {f['of']} ({_fmt(f['fraction'], 0)})")
    return "\n".join(lines)


def write_plots(result: dict, directory: str | Path) -> list[Path]:
    """curves.png (mean learning curve per environment), scores.png (the distribution of
    per-environment scores, with the 75 % line) and, when there is one, profile.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    suite, method = result["suite"], result["method"]
    out = []

    names = list(result["envs"])[:16]  # a readable page; the JSON holds every curve
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        e = result["envs"][name]
        ax.plot(e["curve_updates"], as_array(e["curve"]), marker=".")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(f"{suite}: training-episode return vs agent updates ({method})", fontsize=10)
    fig.tight_layout()
    out.append(directory / f"{suite}_curves.png")
    fig.savefig(out[-1], dpi=90)
    plt.close(fig)

    means = {n: float(np.mean(as_array(e["normalized"]))) for n, e in result["envs"].items()}
    finite = {n: m for n, m in means.items() if math.isfinite(m)}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.4))
    vals = np.array(sorted(finite.values()))
    if vals.size:
        a1.hist(vals, bins=min(30, max(5, vals.size // 2)), color="tab:blue", alpha=0.8)
        a2.bar(np.arange(vals.size), vals, color=np.where(vals < 0.75, "tab:red", "tab:blue"))
    for ax in (a1, a2):
        ax.axvline(0.75, color="k", ls="--", lw=1) if ax is a1 else ax.axhline(0.75, color="k", ls="--", lw=1)
    a1.set_xlabel("score (mean over seeds)")
    a1.set_ylabel("environments")
    a2.set_xlabel("environments, sorted")
    a2.set_ylabel("score")
    title = f"{suite} score distribution ({method})"
    if "fraction_below_75" in result and result["fraction_below_75"]["fraction"] is not None:
        title += f": {result['fraction_below_75']['fraction']:.0%} of levels under 75% of A2C"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out.append(directory / f"{suite}_scores.png")
    fig.savefig(out[-1], dpi=90)
    plt.close(fig)

    prof = result.get("performance_profile")
    if prof:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        taus, p, ci = np.array(prof["taus"]), as_array(prof["profile"]), np.array(prof["ci"], np.float64)
        ax.plot(taus, p)
        ax.fill_between(taus, ci[0], ci[1], alpha=0.3)
        ax.set_xlabel("score τ")
        ax.set_ylabel("fraction of runs > τ")
        ax.set_title(f"{suite} performance profile ({method})", fontsize=10)
        fig.tight_layout()
        out.append(directory / f"{suite}_profile.png")
        fig.savefig(out[-1], dpi=90)
        plt.close(fig)
    return out


# -- MLflow -----------------------------------------------------------------------------------


def mlflow_metrics(results: dict[str, dict]) -> list[tuple[str, float, int]]:
    """``(key, value, step)`` rows: aggregates with CI bounds, each environment's mean score,
    and each learning curve with the agent update as its step."""
    rows = []
    for suite, r in results.items():
        agg = r["aggregate"]
        for k in ("iqm", "mean", "median", "optimality_gap"):
            rows.append((f"{suite}/{k}", agg[k], 0))
            if agg.get(k + "_ci"):
                rows += [(f"{suite}/{k}_ci_low", agg[k + "_ci"][0], 0), (f"{suite}/{k}_ci_high", agg[k + "_ci"][1], 0)]
        if "fraction_below_75" in r:
            rows.append((f"{suite}/fraction_below_75", r["fraction_below_75"]["fraction"], 0))
        for name, e in r["envs"].items():
            norm = as_array(e["normalized"])
            rows.append((f"{suite}/score/{name}", float(np.mean(norm)), 0))
            for step, v in zip(e["curve_updates"], e["curve"]):
                rows.append((f"{suite}/curve/{name}", v, int(step)))
    return [(k, float(v), s) for k, v, s in rows if v is not None and math.isfinite(v)]


def start_mlflow_run(client, uri: str, *, parent_run_id: str | None, experiment: str, run_name: str,
                     params: dict, tags: dict) -> str:
    """A child run of ``parent_run_id`` (in its experiment) when that run exists, else a run
    of its own in ``experiment``."""
    from mlflow.entities import Param, RunTag

    from services import paths, tracking

    tags = dict(tags)
    exp_id = None
    if parent_run_id:
        try:
            exp_id = client.get_run(parent_run_id).info.experiment_id
            tags["mlflow.parentRunId"] = parent_run_id
        except Exception:
            exp_id = None  # a checkpoint whose run is in another store: a run of its own
    if exp_id is None:
        # As `groove train` does: a sqlite store keeps artifacts next to its database.
        db = paths.sqlite_path(uri)
        location = (db.parent / "mlartifacts" / experiment).as_uri() if db is not None else None
        exp_id = tracking.experiment_id(client, experiment, location)
    run = client.create_run(exp_id, tags=tags, run_name=run_name)
    items = [Param(k, str(v)) for k, v in params.items()]
    for i in range(0, len(items), tracking.MAX_PARAMS):
        client.log_batch(run.info.run_id, params=items[i : i + tracking.MAX_PARAMS])
    client.log_batch(run.info.run_id, tags=[RunTag(k, v) for k, v in tags.items()])
    return run.info.run_id


def log_results(client, run_id: str, results: dict[str, dict], files: list[Path]) -> None:
    import time

    from mlflow.entities import Metric

    from services import tracking

    ts = int(time.time() * 1000)
    rows = [Metric(k, v, ts, s) for k, v, s in mlflow_metrics(results)]
    for i in range(0, len(rows), tracking.MAX_BATCH):
        client.log_batch(run_id, metrics=rows[i : i + tracking.MAX_BATCH])
    for f in files:
        client.log_artifact(run_id, str(f), "metatest")
