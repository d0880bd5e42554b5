"""`groove campaign run`: every (arm, seed) of a registered plan trained and scored as Ray Jobs.

Each pass looks at every run's last job, books what ended, and submits what is next: as many
training jobs as the cluster has ``groove_run`` units, seed by seed with the arms interleaved,
and beside them as many scoring jobs (the primary data as early as possible; external η once
every run of the plan is trained). A run's state
is its files (`layout`): nothing lives only in this process, so it can be killed at any
time, and a rerun picks up where the jobs are:

- a run with ``trained.json`` and every score file is done, and skipped;
- a job still running (the cluster outlived the driver) is waited for, not resubmitted;
- a run whose job is gone or stopped resumes from its checkpoints (`groove train --resume`,
  which meta-tests again any validation the interruption lost), and that is not a failure;
- a job that failed counts against ``rules.retries`` and is resumed; past them the run is
  reported as failed and the campaign goes on without it.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import time
from pathlib import Path

from services.campaign import layout, provenance
from services.campaign.jobs import ACTIVE
from services.campaign.layout import CHECKPOINTS, Campaign
from services.campaign.plan import Plan
from services.runtime import paths


def lost_with_its_node(message: str) -> bool:
    """Whether Ray's word on a FAILED job says its driver's node died (the job supervisor went
    with it), rather than that ``groove train`` failed."""
    return "Job supervisor actor died" in message and "node has died" in message


def _has_checkpoint(d: Path) -> bool:
    return d.is_dir() and any(p.name.isdigit() for p in d.iterdir())


class Runner:
    def __init__(self, campaign: Campaign, plan: Plan, jobs, code: Path, say=print):
        self.c, self.plan, self.jobs, self.code, self.say = campaign, plan, jobs, code, say
        self.record = campaign.record
        self.commit = self.record["commit"]
        self.home = paths.groove_home()  # the jobs' too: checkpoints, the A2C cache, the compile cache

    # -- what each run needs --------------------------------------------------------------------

    @property
    def runs(self) -> list[tuple[str, int]]:
        """The plan's runs, then the external η (``(arm, index)``: trained elsewhere, only scored)."""
        return self.plan.runs + self.plan.external_runs

    def missing_scores(self, arm: str, seed: int) -> list[tuple[str, str]]:
        needed = ([(s, self.plan.checkpoint) for s in self.plan.sets] if arm in self.plan.external
                  else self.plan.scores_needed)
        return [(s, w) for s, w in needed if not self.c.score_file(arm, seed, s, w).exists()]

    def state(self, arm: str, seed: int) -> str:
        """done | training | scoring | failed | queued."""
        attempts = self.c.attempts(arm, seed)
        if attempts and "ended" not in attempts[-1]:
            return "scoring" if attempts[-1]["kind"] == "score" else "training"
        if self.failures(attempts) > self.plan.rules.retries:
            return "failed"
        if self.c.trained(arm, seed) is not None and not self.missing_scores(arm, seed):
            return "done"
        return "queued"

    @staticmethod
    def failures(attempts: list[dict]) -> int:
        return sum(1 for a in attempts if a.get("status") == "FAILED")

    # -- one pass -------------------------------------------------------------------------------

    def poll(self) -> None:
        """Book every job that ended since the last look."""
        for arm, seed in self.runs:
            attempts = self.c.attempts(arm, seed)
            if not attempts or "ended" in attempts[-1]:
                continue
            job = attempts[-1]["job"]
            info = self.jobs.info(job)
            status, message = info["status"], info["message"]
            if status in ACTIVE:
                continue
            if status == "FAILED" and lost_with_its_node(message):
                status = "LOST"  # the node that ran its driver went: resumed, not counted against the retries
            self.c.end_attempt(arm, seed, job, status, message, node=info.get("node"))
            name = layout.run_name(arm, seed)
            kind = attempts[-1]["kind"]
            if kind == "score":
                # each score file is whole (written atomically) or absent: stamp what is there,
                # however the job ended; what is missing is scored by the next job
                provenance.stamp_scores(self.c, self.plan, arm, seed, self.commit)
            if status == "SUCCEEDED" and kind == "score":
                self.say(f"campaign {self.c.name}: {name} scored")
            elif status == "SUCCEEDED":
                provenance.write_trained(self.c, self.plan, arm, seed, self.commit)
                self.say(f"campaign {self.c.name}: {name} trained")
            else:
                tail = " ".join(self.jobs.logs(job).strip().splitlines()[-1:])[:200]
                self.say(f"campaign {self.c.name}: {name} {kind} job {job} {status}"
                         f"{': ' + message if message else ''}{' (last line: ' + tail + ')' if tail else ''}")

    def submit_next(self, units: int) -> int:
        """Submit what fits: up to ``units`` training jobs and ``units`` scoring jobs in flight
        (a scoring job's driver only hands out Ray tasks, so it runs beside a training run
        instead of waiting for its unit); how many were submitted."""
        states = {r: self.state(*r) for r in self.runs}
        queued = [r for r in self.runs if states[r] == "queued"]
        trained = [r for r in queued if self.c.trained(*r) is not None]
        # the plan's runs scored first, and the external η only after every run is trained
        scoring = [r for r in trained if r[0] in self.plan.arms] + [r for r in trained if r[0] in self.plan.external]
        training = [r for r in queued if r not in trained]
        free_train = units - sum(1 for s in states.values() if s == "training")
        free_score = units - sum(1 for s in states.values() if s == "scoring")
        if training:  # external η wait: the campaign's own runs come first
            scoring = [r for r in scoring if r[0] in self.plan.arms]
        submitted = 0
        for arm, seed in scoring[:max(0, free_score)]:
            self._submit_score(arm, seed)
            submitted += 1
        for arm, seed in training[:max(0, free_train)]:
            self._submit_train(arm, seed)
            submitted += 1
        return submitted

    def finished(self) -> bool:
        return all(self.state(*r) in ("done", "failed") for r in self.runs)

    # -- submissions ----------------------------------------------------------------------------

    def _job_id(self, arm: str, seed: int, kind: str) -> str:
        n = len(self.c.attempts(arm, seed)) + 1
        salt = hashlib.sha256(f"{self.record['plan_sha256']}".encode()).hexdigest()[:6]
        return f"groove-{self.c.name}-{layout.run_name(arm, seed)}-{kind}{n}-{salt}"

    def _env(self) -> dict[str, str]:
        return {"GROOVE_HOME": str(self.home), "GROOVE_GIT_COMMIT": self.commit,
                # one compile cache for every run of the campaign (each compiles the same functions)
                "JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(self.home / "jax_cache"),
                "MLFLOW_DISABLE_TELEMETRY": "true", "PYTHONUNBUFFERED": "1"}

    def _finished_unbooked(self, arm: str, seed: int) -> bool:
        """A run whose last checkpoint is its final step and whose MLflow run finished: its job
        ended while no campaign driver was there to book it. Booked now, without a job."""
        from services import checkpoints

        ckpt = self.c.checkpoint_dir(arm, seed)
        try:
            meta = checkpoints.Checkpointer(ckpt).latest_meta()
            last = max(checkpoints.Checkpointer(ckpt).steps())
        except Exception:
            return False
        if last < meta["config"]["max_steps"]:
            return False
        record = provenance.write_trained(self.c, self.plan, arm, seed, self.commit)
        if record["status"] != "FINISHED":
            (self.c.run_dir(arm, seed) / "trained.json").unlink()
            return False
        self.say(f"campaign {self.c.name}: {layout.run_name(arm, seed)} had finished training; booked")
        return True

    def _keep_error_log(self, arm: str, seed: int, ckpt: Path) -> None:
        """The traceback of an attempt that died before its first checkpoint, kept beside its
        attempts (the checkpoint folder that held it is about to be cleared)."""
        attempts = self.c.attempts(arm, seed)
        if (ckpt / "error.log").exists() and attempts:
            shutil.copyfile(ckpt / "error.log", self.c.run_dir(arm, seed) / f"error-{attempts[-1]['job']}.log")

    def _retire_earlier_run(self, arm: str, seed: int) -> None:
        """An MLflow run of an earlier attempt that died before its first checkpoint holds
        nothing to resume: it is deleted (MLflow keeps it, recoverable), so each (arm, seed)
        has one run, the one that trains."""
        if not self.c.attempts(arm, seed):
            return
        from services import tracking

        client = tracking.connect(self.c.tracking_uri)
        old = provenance.find_run(client, self.record["experiment"], self.c.name, arm, seed)
        if old is not None:
            client.set_terminated(old.info.run_id, "KILLED")
            client.delete_run(old.info.run_id)
            self.say(f"campaign {self.c.name}: {layout.run_name(arm, seed)}: MLflow run {old.info.run_id} died before "
                     "its first checkpoint; deleted, and the run starts over")

    def _submit_train(self, arm: str, seed: int) -> None:
        ckpt = self.c.checkpoint_dir(arm, seed)
        if _has_checkpoint(ckpt) and self._finished_unbooked(arm, seed):
            return
        cli = ["python", "-m", "services.cli", "train", "--tracking-uri", self.c.tracking_uri]
        if _has_checkpoint(ckpt):
            kind, argv = "resume", [*cli, "--resume", str(ckpt)]
        else:
            kind = "train"
            if ckpt.exists():
                self._keep_error_log(arm, seed, ckpt)
                shutil.rmtree(ckpt)  # a run that died before its first checkpoint starts over
            self._retire_earlier_run(arm, seed)
            argv = [*cli, "--preset", self.plan.preset, "--checkpoint-dir", str(ckpt),
                    "--experiment", self.record["experiment"], "--run-name", layout.run_name(arm, seed),
                    "--parent-run-id", self.c.parent_run_id, "--tag", f"campaign={self.c.name}",
                    "--tag", f"arm={arm}", "--tag", f"seed={seed}", "--description",
                    f"campaign {self.c.name}: arm {arm}, seed {seed}", "-o", f"seed={seed}", "-o", "registry_model=",
                    *[x for o in self.plan.arm_overrides(arm) for x in ("-o", o)]]
        job = self._job_id(arm, seed, kind)
        self.jobs.submit(job, shlex.join(argv), self.code, self._env(), slot=True)
        self.c.add_attempt(arm, seed, {"job": job, "kind": kind})
        self.say(f"campaign {self.c.name}: {layout.run_name(arm, seed)} {'resumed' if kind == 'resume' else 'submitted'}"
                 f" (job {job})")

    def _submit_score(self, arm: str, seed: int) -> None:
        d, ckpt = self.c.run_dir(arm, seed), self.c.checkpoint_dir(arm, seed)
        if arm in self.plan.external:
            from services.campaign.register import repo_root

            provenance.restore_external(self.c, arm, seed, repo_root())
        steps = []
        for which in dict.fromkeys(w for _, w in self.missing_scores(arm, seed)):
            eta = d / f"eta_{which}.groove"
            if not eta.exists():
                steps.append(["python", "-m", "services.cli", "export-eta", "--checkpoint", str(ckpt), "--which",
                              CHECKPOINTS[which], "--out", str(eta)])
        for set_name, which in self.missing_scores(arm, seed):
            s = self.plan.sets[set_name]
            steps.append(["python", "-m", "services.cli", "metatest", "--eta", str(d / f"eta_{which}.groove"),
                          "--method", arm, "--no-mlflow", "--json", str(self.c.score_file(arm, seed, set_name, which)),
                          *s.metatest_args()])
        job = self._job_id(arm, seed, "score")
        self.jobs.submit(job, " && ".join(shlex.join(s) for s in steps), self.code, self._env(), slot=False)
        self.c.add_attempt(arm, seed, {"job": job, "kind": "score"})
        self.say(f"campaign {self.c.name}: {layout.run_name(arm, seed)} scoring (job {job})")

    # -- the loop ---------------------------------------------------------------------------------

    def run(self, units: int, stop, poll_s: float = 5.0) -> bool:
        """Until every run is done or failed, or ``stop`` is set; whether it finished."""
        while not stop.is_set():
            self.poll()
            if self.finished():
                return True
            self.submit_next(units)
            stop.wait(poll_s)
        return False

    def stop_active(self, wait_s: float = 150.0) -> None:
        """`ray job stop` every job in flight (a run writes a checkpoint first) and book them."""
        active = [(a, s, self.c.attempts(a, s)[-1]["job"]) for a, s in self.runs
                  if self.state(a, s) in ("training", "scoring")]
        for _, _, job in active:
            self.jobs.stop(job)
        deadline = time.monotonic() + wait_s
        while active and time.monotonic() < deadline and any(self.jobs.status(j)[0] in ACTIVE for *_, j in active):
            time.sleep(1.0)
        self.poll()
