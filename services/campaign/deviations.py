"""Deviations from a plan, found from what the runs recorded, never from anyone's notes.

A run's record (``trained.json``) holds its logged series as ``[step, value]`` or
``[step, value, timestamp_ms]`` rows and the config it trained with; its ``attempts.json``
the jobs behind it. From those alone:

- **logged twice**: meta-steps whose metrics were logged more than once, i.e. the run was
  resumed from a checkpoint behind the last step it had logged;
- **lost validation**: a step the run's rule validates (0 and every ``metatest_every``) that
  has no validation score, so its "best" η was chosen from fewer points than planned;
- **redone validation**: a validation logged after a resume that started past its step (the
  trainer meta-tests a kept checkpoint again when the interruption lost its score);
- **resumed / restarted / retried**: jobs that resumed a run, started it over before its first
  checkpoint, or followed a failure;
- **failed / missing**: planned runs with no record, and scores a comparison needs but lacks.
"""

from __future__ import annotations

from collections import Counter


def ranges(steps: list[int]) -> list[list[int]]:
    """Sorted steps as ``[first, last]`` runs of consecutive numbers."""
    out: list[list[int]] = []
    for s in sorted(set(steps)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


def expected_validations(config: dict) -> list[int]:
    every, last = config.get("metatest_every") or 0, config.get("max_steps") or 0
    return list(range(0, last + 1, every)) if every else []


def run_deviations(record: dict, attempts: list[dict]) -> list[dict]:
    """Every deviation of one trained run, each ``{"kind", "text", ...}``."""
    out = []
    curves = record.get("curves") or {}
    logged = [row[0] for row in curves.get("grad_norm", [])]
    twice = ranges([s for s, n in Counter(logged).items() if n > 1])
    if twice:
        spans = ", ".join(f"{a}–{b}" if a != b else f"{a}" for a, b in twice)
        out.append({"kind": "logged_twice", "steps": twice,
                    "text": f"steps {spans} logged twice (resumed behind its last logged step)"})
    validations = curves.get("validation_iqm", [])
    got = Counter(row[0] for row in validations)
    expected = expected_validations(record.get("config") or {})
    lost = [s for s in expected if s not in got]
    if lost:
        out.append({"kind": "lost_validation", "steps": lost,
                    "text": f"no validation at step {', '.join(map(str, lost))}: its η was chosen from "
                            f"{len(expected) - len(lost)} of {len(expected)} validations"})
    repeated = sorted(s for s, n in got.items() if n > 1)
    if repeated:
        out.append({"kind": "repeated_validation", "steps": repeated,
                    "text": f"validation at step {', '.join(map(str, repeated))} logged more than once"})
    redone = _redone(curves, attempts)
    if redone:
        out.append({"kind": "redone_validation", "steps": redone,
                    "text": f"validation of step {', '.join(map(str, redone))} redone after a resume lost it"})
    out += attempt_deviations(attempts)
    return out


def _redone(curves: dict, attempts: list[dict]) -> list[int]:
    """Validations logged after a resume whose step is behind what the run had logged before it.

    A resume is seen in the jobs (a resume attempt's submission time) or, for runs whose
    tracker logged again what it had logged (older runs), where the logged steps go back."""
    grad = sorted((row for row in curves.get("grad_norm", []) if len(row) > 2), key=lambda r: r[2])
    times = [_ms(a["submitted"]) for a in attempts if a.get("kind") == "resume" and a.get("submitted")]
    top, replaying = -1, False
    for step, _, t in grad:
        if step <= top and not replaying:
            times.append(t)
        replaying = step <= top
        top = max(top, step)
    out = set()
    for t in times:
        before = [row[0] for row in grad if row[2] < t]
        reached = max(before) if before else -1
        out |= {row[0] for row in curves.get("validation_iqm", []) if len(row) > 2 and row[2] >= t and row[0] < reached}
    return sorted(out)


def _ms(iso: str) -> float:
    import calendar
    import time

    return calendar.timegm(time.strptime(iso, "%Y-%m-%dT%H:%M:%SZ")) * 1000.0


def attempt_deviations(attempts: list[dict]) -> list[dict]:
    out = []
    trains = [a for a in attempts if a.get("kind") in ("train", "resume")]
    resumes = [a for a in trains if a["kind"] == "resume"]
    failed = [a for a in attempts if a.get("status") == "FAILED"]
    restarts = [a for a in trains[1:] if a["kind"] == "train"]
    if resumes:
        why = Counter(_cause(trains[i - 1]) for i, a in enumerate(trains) if a["kind"] == "resume" and i > 0)
        out.append({"kind": "resumed", "count": len(resumes),
                    "text": f"resumed {len(resumes)}× from its checkpoints ("
                            + ", ".join(f"{n}× after {c}" for c, n in why.items()) + ")"})
    if restarts:
        out.append({"kind": "restarted", "count": len(restarts),
                    "text": f"started over {len(restarts)}× (no checkpoint had been written)"})
    if failed:
        out.append({"kind": "retried", "count": len(failed),
                    "text": f"{len(failed)} job(s) failed: " + "; ".join(
                        f"{a['kind']} {a.get('message', '')[:80]}".strip() for a in failed)})
    return out


def _cause(attempt: dict) -> str:
    status = attempt.get("status", "?")
    return {"LOST": "its cluster went away", "STOPPED": "a stop", "FAILED": "a failure"}.get(status, status.lower())
