"""`groove campaign status` shows how far a run in flight is, from its job's log."""

from services.campaign.status import last_progress


def test_the_latest_progress_line_of_a_job_log_is_shown():
    log = ("groove train: 1 Ray learner x 16 lifetimes\nmeta-step 40/800  1.10 s/step, ETA 14:00\n"
           "(Learner pid=12) a line of a worker\nmeta-step 80/800  1.12 s/step, ETA 13:20, regret 0.2\n")
    assert last_progress(log) == "meta-step 80/800  1.12 s/step, ETA 13:20, regret 0.2"
    assert last_progress("groove train: compiling\n") == ""


def test_the_eta_is_the_longer_of_the_training_and_the_scoring_queue(tmp_path):
    import json
    from pathlib import Path

    from services.campaign import plan as plan_mod
    from services.campaign.layout import Campaign
    from services.campaign.runner import Runner
    from services.campaign.status import _Offline, eta

    plan = plan_mod.load(Path(__file__).resolve().parent / "smoke_plan.yaml")  # 2 arms x 2 seeds, one set
    c = Campaign(plan.name, tmp_path, "")
    (tmp_path / "campaign.json").write_text(json.dumps({"name": plan.name, "commit": "c" * 40}))
    d = c.run_dir("lpg", 0)
    d.mkdir(parents=True)
    (d / "attempts.json").write_text(json.dumps([
        {"job": "t", "kind": "train", "submitted": "2026-12-24T10:00:00Z", "ended": "2026-12-24T10:20:00Z",
         "status": "SUCCEEDED"},
        {"job": "x", "kind": "train", "submitted": "2026-12-24T09:00:00Z", "ended": "2026-12-24T09:01:00Z",
         "status": "STOPPED"},  # a stopped job does not shorten the mean
        {"job": "s", "kind": "score", "submitted": "2026-12-24T10:20:00Z", "ended": "2026-12-24T10:30:00Z",
         "status": "SUCCEEDED"}]))
    (d / "trained.json").write_text("{}")
    (d / "dense.best.json").write_text("{}")
    runner = Runner(c, plan, _Offline(), code=None, say=lambda m: None)
    states = {r: runner.state(*r) for r in runner.runs}
    line = eta(c, runner, states)  # 3 to train at 20 min = 60 min, against 3 to score at 10 min
    assert "(1.0 h: 3 to train at 20 min, 3 to score at 10 min, side by side)" in line, line


def test_a_job_whose_drivers_node_died_is_lost_not_failed():
    from services.campaign.runner import lost_with_its_node

    # as Ray 2.60 words it when the link of the server that runs the job's driver is cut
    assert lost_with_its_node("Job supervisor actor died: The actor died unexpectedly before finishing this task.\n"
                              "The actor died because its node has died. Node Id: 2b65c870")
    assert not lost_with_its_node("Job entrypoint command failed with exit code 1, last available logs: ...")
