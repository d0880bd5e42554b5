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
        lines.append(f"  {layout.run_name(arm, seed):<24} {s:<9}{f' resumed {resumed}x' if resumed else ''}{extra}")
    counts = Counter(s for r, s in states.items() if r in plan.runs)
    lines.append("  " + ", ".join(f"{counts.get(k, 0)} {k}" for k in ("done", "training", "scoring", "queued", "failed")))
    lines.append("  " + eta(campaign, runner, states))
    return lines


def last_progress(log: str) -> str:
    """The job's latest progress line (`groove train` writes one each 5 %: meta-step, rate, ETA)."""
    lines = [ln.strip() for ln in log.splitlines() if ln.strip().startswith(("meta-step", "metatest"))]
    return lines[-1][:120] if lines else ""


def eta(campaign, runner, states) -> str:
    spans = []
    for (arm, seed), s in states.items():
        attempts = campaign.attempts(arm, seed)
        if s == "done" and attempts and all("ended" in a for a in attempts):
            spans.append(sum(_ts(a["ended"]) - _ts(a["submitted"]) for a in attempts))
    left = sum(1 for s in states.values() if s in ("queued", "training", "scoring"))
    if not left:
        return "ETA: nothing left"
    if not spans:
        return f"ETA: unknown until a run is done ({left} to go)"
    per_run = sum(spans) / len(spans)
    in_flight = [(a, sd) for (a, sd), s in states.items() if s in ("training", "scoring")]
    done_share = 0.0
    for arm, seed in in_flight:
        started = _ts(campaign.attempts(arm, seed)[-1]["submitted"])
        done_share += min(0.95, (time.time() - started) / per_run)
    remaining_s = max(0.0, (left - done_share) * per_run)
    finish = time.strftime("%Y-%m-%d %H:%M", time.localtime(time.time() + remaining_s))
    return f"ETA: {finish} ({remaining_s / 3600:.1f} h: {left} runs to go at {per_run / 60:.0f} min a run, as many at once as ran so far)"
