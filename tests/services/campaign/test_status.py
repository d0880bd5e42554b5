"""`groove campaign status` shows how far a run in flight is, from its job's log."""

from services.campaign.status import last_progress


def test_the_latest_progress_line_of_a_job_log_is_shown():
    log = ("groove train: 1 Ray learner x 16 lifetimes\nmeta-step 40/800  1.10 s/step, ETA 14:00\n"
           "(Learner pid=12) a line of a worker\nmeta-step 80/800  1.12 s/step, ETA 13:20, regret 0.2\n")
    assert last_progress(log) == "meta-step 80/800  1.12 s/step, ETA 13:20, regret 0.2"
    assert last_progress("groove train: compiling\n") == ""
