"""The meta-test hook of meta-training: at step 0 and every M meta-steps a small
Grid-World meta-test of the current η, on the run's *validation* levels, runs as Ray
tasks, off the critical path.

The validation levels (``validation_NNN``) come from the run's own training distribution
under a seed of their own (`suites.VALIDATION_SEED`), so they share no level with the
training stream or with `groove metatest`'s held-out test set; they choose the run's
best checkpoint (`services.retention`), and nothing is reported on them as a result.
M is a multiple of the checkpoint interval, so every validated η is a checkpoint.

The coordinator calls `on_step` after each meta-step. A launch snapshots η (the tasks get
it through the object store) and returns at once. Finished meta-tests are collected
without waiting, and their aggregate is logged to the training run at the step whose η
they tested, so a late result lands where it belongs on the curve. Training never waits
for a meta-test, except at the very end of a run that finished normally, when pending
ones are collected so the last point is not lost; a stopped run drops them.
"""

from __future__ import annotations

from pathlib import Path

import jax

from groove_core.evaluation.suites import Budget, validation_name
from services import metatest
from services.metatest import figures, write_json
from services.metatest.baseline_cache import BaselineCache


class PeriodicMetatest:
    def __init__(self, job, tracker, executor=None, cache: BaselineCache | None = None, validation=None,
                 artifact_dir=None, on_new_best=None):
        self.on_new_best = on_new_best  # (step, η) when a validated η becomes the run's best
        self.every = job.metatest_every
        self.artifact_dir = Path(artifact_dir) / "validation" if artifact_dir is not None else None
        self.rule = job.lpg
        self.tracker = tracker
        self.validation = validation  # a `retention.Validation`: where the scores go
        envs = tuple(validation_name(i) for i in range(job.metatest_levels))
        budget = Budget(updates=job.metatest_updates, num_envs=job.meta.num_envs,
                        rollout_len=job.meta.rollout_len, eval_episodes=job.eval_episodes)
        self.request = metatest.SuiteRequest("gridworld", envs, job.metatest_seeds, budget, job.metatest_seeds,
                                             level_dist=job.levels)
        self.executor = executor if executor is not None else metatest.RayExecutor()
        self.cache = cache if cache is not None else BaselineCache()
        self.pending: list[tuple[int, metatest.PendingMetatest, object]] = []  # (step, its meta-test, η or None)
        self.logged: list[int] = []  # meta-steps whose result reached the tracker
        self.aggregates: dict[int, dict] = {}  # meta-step -> its validation aggregate

    def on_step(self, step: int, eta) -> None:
        self.collect(wait=False)
        if self.every and step % self.every == 0:
            self.launch(step, eta)

    def launch(self, step: int, eta) -> None:
        """Start the meta-test of ``eta``, the η of meta-step ``step``; returns at once."""
        pending = metatest.submit_metatest(
            [self.request], self.rule, jax.device_get(eta), self.executor, self.cache,
            info={"source": {"meta_step": step}},
        )
        self.pending.append((step, pending, jax.device_get(eta) if self.on_new_best else None))
        if self.validation is not None:
            self.validation.expect(step)

    def collect(self, wait: bool) -> None:
        """Log every finished meta-test (all of them, waiting, when ``wait``)."""
        still = []
        for step, pending, eta in self.pending:
            if wait or pending.ready():
                if self._log(step, pending.result()["gridworld"]) and self.on_new_best is not None:
                    self.on_new_best(step, eta)
            else:
                still.append((step, pending, eta))
        self.pending = still

    def _log(self, step: int, result: dict) -> bool:
        """Log one result; whether its η is now the run's best."""
        agg = result["aggregate"]
        metrics = {
            "validation/gridworld_iqm": agg["iqm"],
            "validation/gridworld_iqm_ci_low": agg["iqm_ci"][0],
            "validation/gridworld_iqm_ci_high": agg["iqm_ci"][1],
            "validation/gridworld_mean": agg["mean"],
            "validation/gridworld_optimality_gap": agg["optimality_gap"],
        }
        if "fraction_below_75" in result:
            metrics["validation/gridworld_fraction_below_75"] = result["fraction_below_75"]
        if self.tracker is not None:
            self.tracker.log_metrics(metrics, step)
        best = self.validation.record(step, agg["iqm"], agg["iqm_ci"]) if self.validation is not None else False
        self.aggregates[step] = agg
        self.logged.append(step)
        if self.artifact_dir is not None and self.tracker is not None:
            for path in self._write_artifacts(step, result):
                self.tracker.log_artifact(path, "validation")
        return best

    def _write_artifacts(self, step: int, result: dict) -> list[Path]:
        """This meta-test's result as JSON, and the validation IQM over the steps so far
        (with its 95 % CI band) as a figure."""
        self.artifact_dir.mkdir(parents=True, exist_ok=True)
        out = self.artifact_dir / f"step_{step:06d}.json"
        write_json(out, result)
        scores = self.validation.scores if self.validation is not None else {s: a["iqm"] for s, a in self.aggregates.items()}
        cis = self.validation.cis if self.validation is not None else {s: a["iqm_ci"] for s, a in self.aggregates.items()}
        steps = sorted(scores)
        plt = figures.pyplot()
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        ax.plot(steps, [scores[s] for s in steps], marker="o", color="tab:red", label="validation IQM")
        banded = [s for s in steps if s in cis]
        if banded:
            figures.band(ax, banded, [cis[s][0] for s in banded], [cis[s][1] for s in banded], "tab:red")
        figures.a2c_line(ax)
        ax.set_xlabel("meta-step")
        ax.set_ylabel("A2C-normalised return (IQM, 95% CI)")
        ax.set_title(f"Validation: {len(self.request.envs)} levels of the training distribution", fontsize=10)
        ax.legend(fontsize=8)
        return [out, *figures.save(fig, self.artifact_dir / "validation_iqm.png")]

    def best(self) -> tuple[int, dict] | None:
        """``(step, {"iqm", "iqm_ci"})`` of the run's best validated η (the checkpoint
        retention's choice, over this process and the ones it resumed), or None."""
        v = self.validation
        if v is None:
            if not self.aggregates:
                return None
            step = max(self.aggregates, key=lambda s: self.aggregates[s]["iqm"])
            return step, self.aggregates[step]
        step = v.best_step()
        if step is None:
            return None
        return step, {"iqm": v.scores[step], "iqm_ci": v.cis.get(step, [float("nan")] * 2)}
