"""`groove campaign status`: every run's state and an ETA, from the campaign's files.

A run's state is what its files say (`runner.Runner.state`); a job booked as in flight is
shown with what the campaign's local head says of it, when that is up. Status writes nothing:
`groove campaign run` books what ends. The ETA is the mean time a run
took to train and score so far, times the runs still to go, spread over the runs at once,
less what the runs in flight have done already (their latest logged meta-step).
"""

from __future__ import annotations

import calendar
import time
from collections import Counter

from services.campaign import jobs as jobs_mod
from services.campaign import layout
from services.campaign.runner import Runner


def _ts(iso: str) -> float:
    return calendar.timegm(time.strptime(iso, "%Y-%m-%dT%H:%M:%SZ"))


class _Offline:
    """Job states as last booked, when no job server is up to ask."""

    def status(self, job):
        return "RUNNING", ""

    def info(self, job):
        return {"status": "RUNNING", "message": "", "node": None}


def status_lines(campaign, plan) -> list[str]:
    head = (campaign.local() or {}).get("head")
    jobs = _Offline()
    live = False
    if head and jobs_mod._pid_alive(head.get("pid")) and jobs_mod._answers(head["url"]):
        jobs, live = jobs_mod.LocalHead(head).client(), True
    runner = Runner(campaign, plan, jobs, code=None, say=lambda m: None)  # read-only: `run` books what ends
    states = {r: runner.state(*r) for r in runner.runs}
    lines = [f"campaign {plan.name} (commit {campaign.record['commit'][:10]}, plan {campaign.record['plan_sha256'][:12]})"
             + ("" if live or not any(s in ("training", "scoring") for s in states.values())
                else "; no job server up: in-flight states as last booked")]
    for (arm, seed), s in states.items():
        attempts = campaign.attempts(arm, seed)
        extra = ""
        if attempts:
            last = attempts[-1]
            now = last.get("status") or (jobs.status(last["job"])[0] if live else "booked as in flight")
            extra = f"  job {last['job']} ({last['kind']}, {now})"
            if live and "ended" not in last:
                step = last_progress(jobs.logs(last["job"]))
                extra += f": {step}" if step else ""
        resumed = sum(a["kind"] == "resume" for a in attempts)
        shown = "to score" if s == "queued" and campaign.trained(arm, seed) is not None else s  # trained, not scored
        lines.append(f"  {layout.run_name(arm, seed):<24} {shown:<9}{f' resumed {resumed}x' if resumed else ''}{extra}")
    counts = Counter(s for r, s in states.items() if r in plan.runs)
    lines.append("  " + ", ".join(f"{counts.get(k, 0)} {k}" for k in ("done", "training", "scoring", "queued", "failed")))
    lines.append("  " + eta(campaign, runner, states))
    return lines


def last_progress(log: str) -> str:
    """The job's latest progress line (`groove train` writes one each 5 %: meta-step, rate, ETA)."""
    lines = [ln.strip() for ln in log.splitlines() if ln.strip().startswith(("meta-step", "metatest"))]
    return lines[-1][:120] if lines else ""


def eta(campaign, runner, states) -> str:
    """Training and scoring run side by side (one of each per run unit), so what is left is the
    longer of the two queues: the runs still to train at the mean time a training took, and the
    runs (and external η) still to score at the mean time a scoring took; from jobs that ended
    SUCCEEDED, so a stopped or lost one does not shorten the mean."""
    spans = {"train": [], "score": []}
    for arm, seed in runner.runs:
        for a in campaign.attempts(arm, seed):
            if a.get("status") == "SUCCEEDED" and "ended" in a:
                spans["score" if a["kind"] == "score" else "train"].append(_ts(a["ended"]) - _ts(a["submitted"]))
    to_train = sum(1 for r in runner.plan.runs if campaign.trained(*r) is None and states[r] != "failed")
    to_score = sum(1 for r, st in states.items() if st not in ("done", "failed"))
    if not to_score:
        return "ETA: nothing left"
    if (to_train and not spans["train"]) or not spans["score"]:
        return f"ETA: unknown until a run has trained and one has been scored ({to_train} to train, {to_score} to score)"
    per_train = sum(spans["train"]) / len(spans["train"]) if spans["train"] else 0.0
    per_score = sum(spans["score"]) / len(spans["score"])
    remaining_s = max(to_train * per_train, to_score * per_score)
    finish = time.strftime("%Y-%m-%d %H:%M", time.localtime(time.time() + remaining_s))
    return (f"ETA: {finish} ({remaining_s / 3600:.1f} h: {to_train} to train at {per_train / 60:.0f} min, {to_score} to "
            f"score at {per_score / 60:.0f} min, side by side)")
