"""A smoke campaign end to end, as a user runs it: `groove campaign register`, `run` on the
embedded default (a Ray head of the campaign's own on 127.0.0.1, runs as Ray Jobs), the
driver and its whole cluster SIGKILLed mid-way, `run` again, `status`, `report`.

The campaign registers from a clone of this repository's HEAD (registration refuses a tree
with uncommitted changes), so it tests what is committed. The processes it starts are
ended by their PIDs: the driver's session and the head's process tree.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.campaign.jobs import descendants, stop_tree

REPO = Path(__file__).resolve().parents[2]
PLAN = Path("tests/services/campaign/smoke_plan.yaml")


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    root = tmp_path_factory.mktemp("campaign")
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(REPO), str(root / "repo")], check=True)
    return root


def groove(clone, *args, timeout=900, **kw):
    env = {**os.environ, "GROOVE_HOME": str(clone / "home"), "MLFLOW_DISABLE_TELEMETRY": "true"}
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=clone / "repo", env=env,
                          capture_output=True, text=True, timeout=timeout, **kw)


def pointer(clone) -> dict:
    return json.loads((clone / "home" / "campaigns" / "smoke-campaign.json").read_text())


def wait_for(predicate, timeout: float, what: str, proc=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the campaign driver ended ({proc.returncode}) before {what}")
        time.sleep(1.0)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_killed_campaign_resumes_where_its_runs_are(clone):
    reg = groove(clone, "campaign", "register", str(PLAN))
    assert reg.returncode == 0, reg.stderr
    assert "power 0.00 at a difference of 0.1" in reg.stdout and "seeds per arm would give 80 %" in reg.stdout

    edited = clone / "repo" / PLAN
    text = edited.read_text()
    edited.write_text(text.replace("smallest_effect: 0.1", "smallest_effect: 0.2"))
    again = groove(clone, "campaign", "register", str(PLAN))
    assert again.returncode == 2 and "frozen" in again.stderr and "Traceback" not in again.stderr
    refused = groove(clone, "campaign", "status", "smoke-campaign")
    assert refused.returncode == 2 and "edited after" in refused.stderr
    edited.write_text(text)

    runs = clone / "home" / "campaigns" / "smoke-campaign" / "runs"
    ckpts = clone / "home" / "checkpoints" / "campaigns" / "smoke-campaign"
    env = {**os.environ, "GROOVE_HOME": str(clone / "home")}
    log = open(clone / "run1.log", "w")
    driver = subprocess.Popen([sys.executable, "-m", "services.cli", "campaign", "run", "smoke-campaign",
                               "--poll-s", "1"], cwd=clone / "repo", env=env, stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)
    try:
        # the first run finished and scored (as the campaign booked it), the second one past
        # its first checkpoint
        def booked_done(run):
            f = runs / run / "attempts.json"
            return f.exists() and json.loads(f.read_text())[-1].get("status") == "SUCCEEDED" and \
                json.loads(f.read_text())[-1]["kind"] == "score"

        wait_for(lambda: booked_done("lpg-0") and (ckpts / "groove-0").is_dir()
                 and any(p.name.isdigit() for p in (ckpts / "groove-0").iterdir()),
                 900, "the first run scored and the second checkpointed", driver)
    finally:
        head = pointer(clone).get("head") or {}
        # the machine goes away: the driver, the head and every job and actor under it
        doomed = [driver.pid, *descendants(driver.pid)]
        if head.get("pid"):
            doomed += [head["pid"], *descendants(head["pid"])]
        for pid in doomed:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        driver.wait(timeout=30)
        log.close()
    interrupted = json.loads((runs / "groove-0" / "attempts.json").read_text())
    assert "ended" not in interrupted[-1]  # booked as in flight when the machine went
    first = json.loads((runs / "lpg-0" / "attempts.json").read_text())

    status = groove(clone, "campaign", "status", "smoke-campaign")
    assert status.returncode == 0 and "lpg-0" in status.stdout and "done" in status.stdout

    try:
        second = groove(clone, "campaign", "run", "smoke-campaign", "--poll-s", "1", timeout=1500)
    finally:
        head = pointer(clone).get("head") or {}
        if head.get("pid"):
            stop_tree(head["pid"])
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert "groove-0 resumed" in second.stdout
    assert json.loads((runs / "lpg-0" / "attempts.json").read_text()) == first  # finished: skipped
    attempts = json.loads((runs / "groove-0" / "attempts.json").read_text())
    assert [a["kind"] for a in attempts] == ["train", "resume", "score"]
    assert attempts[0]["status"] == "LOST" and attempts[1]["status"] == "SUCCEEDED"

    rep = groove(clone, "campaign", "report", "smoke-campaign")
    assert rep.returncode == 0, rep.stderr
    report = json.loads((clone / "home" / "campaigns" / "smoke-campaign" / "report.json").read_text())
    assert report["outcome"] in ("confirmed", "refuted", "inconclusive")
    found = {(d["run"], d["kind"]) for d in report["deviations"]}
    assert ("groove-0", "resumed") in found
    assert not any(kind in ("lost_validation", "missing_run", "missing_scores") for _, kind in found), found
    trained = json.loads((runs / "groove-0" / "trained.json").read_text())
    assert sorted({row[0] for row in trained["curves"]["validation_iqm"]}) == [0, 3, 6]
    score = json.loads((runs / "groove-0" / "dense.best.json").read_text())
    assert score["source"]["arm"] == "groove" and score["source"]["train_commit"] == report["commit"]
    assert len(score["source"]["eta_sha256"]) == 64
    assert (clone / "home" / "campaigns" / "smoke-campaign" / "report.md").read_text().count("groove-0") >= 2

    # The resumed run is the uninterrupted one: the same η, bit for bit, as a run of the same
    # seed and config trained in one go.
    plain = clone / "plain"
    overrides = [x for o in ["seed=0", "registry_model=", "max_steps=6", "checkpoint_every=3", "metatest_every=3",
                             "metatest_levels=2", "metatest_seeds=1", "metatest_updates=3", "system_metrics_every_s=0",
                             "curriculum.score=algorithmic_regret"] for x in ("-o", o)]
    one_go = groove(clone, "train", "--preset", "smoke", "--checkpoint-dir", str(plain), *overrides)
    assert one_go.returncode == 0, one_go.stderr[-2000:]
    exported = groove(clone, "export-eta", "--checkpoint", str(plain), "--which", "best", "--out", str(clone / "p.groove"))
    assert exported.returncode == 0, exported.stderr
    from groove_core import portable

    a = portable.read_eta_file(clone / "p.groove")[1]
    b = portable.read_eta_file(runs / "groove-0" / "eta_best.groove")[1]
    assert a == b
