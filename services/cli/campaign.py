"""`groove campaign`: a pre-registered, many-seed comparison of arms as one command.

    groove campaign register PLAN [--dir DIR] [--tracking-uri URI]
    groove campaign run NAME [--address URL] [--dir DIR]
    groove campaign status NAME [--dir DIR]
    groove campaign report NAME [--dir DIR]
    groove campaign report --plan PLAN --dir DIR      # runs scored elsewhere (an unregistered campaign)

The plan format is in `services/campaign/plan.py`; what each command does in its module
(`register`, `runner`, `report`). ``--address``: a Ray cluster's job server (its dashboard
address, e.g. http://head:8265); without it the campaign starts a Ray head of its own on
127.0.0.1 that runs one run at a time.
"""

from __future__ import annotations

import os
import signal
import threading
import time

from services.runtime.errors import RuntimeFailure, UsageError


def add_parser(sub) -> None:
    p = sub.add_parser("campaign", help="a pre-registered many-seed comparison: register, run, status, report",
                       description="Campaigns: many meta-training runs, one pre-registered question.")
    verbs = p.add_subparsers(dest="verb", required=True, parser_class=type(p))
    r = verbs.add_parser("register", help="freeze a plan: MLflow parent run, commit, power")
    r.add_argument("plan", metavar="PLAN")
    r.add_argument("--dir", default=None, help="the campaign's files (default: <groove home>/campaigns/NAME)")
    r.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: the groove home's store)")
    r.set_defaults(run=_register)
    for verb, fn, text in (("run", _run, "train and score every (arm, seed) as Ray Jobs"),
                           ("status", _status, "done, running, queued, failed, and an ETA"),
                           ("report", _report, "the pre-registered outcome, runs, p, power, deviations")):
        v = verbs.add_parser(verb, help=text)
        v.add_argument("name", metavar="NAME", nargs="?" if verb == "report" else None)
        if verb == "report":
            v.add_argument("--dir", action="append", default=None,
                           help="the campaign's files, where register put them elsewhere; with --plan, repeat it to "
                                "read runs kept in several folders (the report goes to the first)")
        else:
            v.add_argument("--dir", default=None, help="the campaign's files, where register put them elsewhere")
        if verb == "run":
            v.add_argument("--address", default=None, metavar="URL",
                           help="a Ray cluster's job server (http://head:8265); default: a head of its own on 127.0.0.1")
            v.add_argument("--poll-s", type=float, default=5.0, help=argparse_suppress())
        if verb == "report":
            v.add_argument("--plan", default=None, help="with --dir: report runs scored outside a registered campaign")
        v.set_defaults(run=fn)


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS


def _say(msg: str) -> None:
    print(msg, flush=True)


def _register(args) -> int:
    from services.campaign.register import register

    register(args.plan, args.dir, args.tracking_uri, say=_say)
    return 0


def _load(args):
    from services.campaign import plan as plan_mod
    from services.campaign.layout import Campaign
    from services.campaign.register import check_frozen

    campaign = Campaign.find(args.name, args.dir)
    check_frozen(campaign)
    return campaign, plan_mod.load(campaign.plan_file)


def _run(args) -> int:
    from services.campaign import jobs as jobs_mod
    from services.campaign import layout
    from services.campaign.runner import Runner

    campaign, plan = _load(args)
    commit = campaign.record["commit"]
    code = _code_tree(commit)
    head = None
    if args.address:
        client = jobs_mod.Jobs(args.address)
        units = client.run_units()
        if units < 1:
            raise UsageError(f"the cluster at {args.address} declares no '{jobs_mod.RUN_RESOURCE}' resource: start the "
                             "nodes that may host a run with --resources '{\"groove_run\": 1}' (docs/cluster.md)")
    else:
        head, started = jobs_mod.LocalHead.attach_or_start(campaign.local().get("head"))
        campaign.save_pointer(head=head.state)
        _say(f"groove campaign: {'started' if started else 'joined'} the campaign's Ray head at {head.state['url']} "
             f"(one run at a time; a job's log: RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH={head.state['token']} "
             f"ray job logs --address {head.state['url']} JOB)")
        client, units = head.client(), 1
    from services.campaign.register import restore_parent

    restore_parent(campaign, plan, say=_say)
    runner = Runner(campaign, plan, client, code, say=_say)
    stop = threading.Event()

    def on_signal(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        _say("groove campaign: stopping; each run in flight writes a checkpoint (run again to resume)")
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        _say(f"groove campaign: {plan.name}: {len(plan.runs)} runs ({', '.join(plan.arms)} × seeds "
             f"{','.join(map(str, plan.seeds))}), {units} at once; {_counts(runner)}")
        finished = runner.run(units, stop, poll_s=args.poll_s)
        if not finished:
            runner.stop_active()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if head is not None and (finished or stop.is_set()):
        head.stop()
        campaign.save_pointer(head=None)
    _say(f"groove campaign: {plan.name}: {_counts(runner)}")
    if not finished:
        return 130
    _say(f"groove campaign: every run is in; the outcome: groove campaign report {plan.name}")
    failed = [layout.run_name(*r) for r in runner.runs if runner.state(*r) == "failed"]
    return 1 if failed else 0


def _code_tree(commit: str):
    """The registered commit's files, as every job runs them (Ray ships them to its host)."""
    import subprocess

    from services.campaign import layout
    from services.campaign.register import repo_root

    d = layout.code_dir(commit)
    if (d / "pyproject.toml").exists():
        return d
    tmp = d.with_name(d.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(repo_root()), "archive", commit, "--", ".", ":(exclude)docs/results"],
                             capture_output=True)
    if archive.returncode != 0:
        raise RuntimeFailure(f"git archive {commit[:10]} failed: {archive.stderr.decode()[:200]}")
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive.stdout, check=True)
    os.replace(tmp, d)
    return d


def _counts(runner) -> str:
    from collections import Counter

    c = Counter(runner.state(*r) for r in runner.plan.runs)
    text = ", ".join(f"{c.get(k, 0)} {k}" for k in ("done", "training", "scoring", "queued", "failed"))
    external = runner.plan.external_runs
    if external:
        text += f"; external η scored: {sum(runner.state(*r) == 'done' for r in external)} of {len(external)}"
    return text


def _status(args) -> int:
    from services.campaign.status import status_lines

    campaign, plan = _load(args)
    for line in status_lines(campaign, plan):
        print(line)
    return 0


def _report(args) -> int:
    from pathlib import Path

    from services.campaign import layout, report
    from services.campaign import plan as plan_mod
    from services.campaign.layout import Campaign

    if args.plan:
        if not args.dir or args.name:
            raise UsageError("report --plan PLAN takes --dir DIR (the runs' files) and no NAME")
        plan = plan_mod.load(args.plan)
        campaign = Campaign(plan.name, Path(args.dir[0]), "", tuple(Path(d) for d in args.dir[1:]))
        record = {"plan_sha256": plan_mod.sha256(Path(args.plan)), "name": plan.name}
    else:
        if not args.name:
            raise UsageError("report NAME (or --plan PLAN --dir DIR)")
        if args.dir and len(args.dir) > 1:
            raise UsageError("report NAME takes one --dir (several are for --plan: an unregistered study's folders)")
        args.dir = args.dir[0] if args.dir else None
        campaign, plan = _load(args)
        record = campaign.record
    if not campaign.record:
        campaign.dir.mkdir(parents=True, exist_ok=True)
    built = report.build(campaign, plan, record)
    from services.metatest import json_safe

    layout.write_json(campaign.dir / "report.json", json_safe(built))
    (campaign.dir / "report.md").write_text(report.markdown(built, plan))
    figures = report.figure(built, plan, campaign.dir / "report.png")
    if record.get("parent_run_id") and campaign.tracking_uri:
        _log_report(campaign, built, figures)
    print(report.sentence(built, plan).replace("**", ""))
    print(f"groove campaign: report in {campaign.dir / 'report.md'} ({len(built['deviations'])} deviation(s) found)")
    return 0


def _log_report(campaign, built: dict, figures) -> None:
    from services import tracking

    client = tracking.connect(campaign.tracking_uri)
    run_id = campaign.parent_run_id
    for f in ("report.json", "report.md", *(p.name for p in figures)):
        client.log_artifact(run_id, str(campaign.dir / f), "report")
    perm = built["primary"].get("permutation") or {}
    if perm:
        client.log_metric(run_id, "campaign/primary_p", perm["p"])
        client.log_metric(run_id, "campaign/primary_difference", built["primary"]["difference"])
    client.set_tag(run_id, "groove.outcome", built["outcome"])
    if built["primary"].get("complete"):
        client.set_terminated(run_id, "FINISHED", end_time=int(time.time() * 1000))
