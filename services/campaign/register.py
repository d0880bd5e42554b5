"""`groove campaign register PLAN`: freeze a plan before any of its runs starts.

Registration refuses a checkout with uncommitted changes to tracked files (the campaign
trains at a commit, and a commit is what the report cites), records the plan, its sha256
and the commit in an MLflow parent run, copies the plan beside the campaign's files, and
states the power of the primary test at the smallest effect of interest. A plan is frozen
from then on: registering an edited plan under the same name is refused, and so is
running a campaign whose plan file changed since (`check_frozen`).
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from services.campaign import layout, power
from services.campaign import plan as plan_mod
from services.campaign.layout import Campaign, write_json
from services.runtime import paths
from services.runtime.errors import RuntimeFailure, UsageError


def repo_root() -> Path:
    """The checkout that holds this code."""
    here = Path(__file__).resolve().parent
    out = subprocess.run(["git", "-C", str(here), "rev-parse", "--show-toplevel"], capture_output=True, text=True)
    if out.returncode != 0:
        raise UsageError("a campaign trains at a commit: run it from a git checkout of groove")
    return Path(out.stdout.strip())


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True).stdout.strip()


def clean_commit(repo: Path) -> str:
    dirty = _git(repo, "status", "--porcelain", "--untracked-files=no")
    if dirty:
        first = dirty.splitlines()[0].strip()
        raise UsageError(f"the checkout has uncommitted changes ({first}{' …' if len(dirty.splitlines()) > 1 else ''}); "
                         "commit them first: a campaign trains at a commit")
    return _git(repo, "rev-parse", "HEAD")


def spread_of(plan, directory_of) -> tuple[float, str]:
    """The SD the power is stated at: the plan's, or the pooled within-arm SD of a finished
    campaign's per-run primary statistic."""
    if plan.spread is not None:
        return plan.spread, "stated in the plan"
    other = directory_of(plan.spread_from)
    report = layout.read_json(other.dir / "report.json")
    if not report:
        raise UsageError(f"spread_from: campaign {plan.spread_from!r} has no report yet (groove campaign report)")
    groups = [r["per_run"] for r in report["primary"]["arms"].values()]
    return power.pooled_sd(groups), f"pooled within-arm SD of campaign {plan.spread_from}'s runs"


def register(plan_path: str, directory: str | None, tracking_uri: str | None, say=print) -> Campaign:
    plan = plan_mod.load(plan_path)  # UsageError (exit 2) before anything else
    repo = repo_root()
    digest = plan_mod.sha256(Path(plan_path))
    try:
        existing = Campaign.find(plan.name, directory)
    except UsageError:
        existing = None
    if existing is not None:
        if existing.record.get("plan_sha256") == digest:
            say(f"groove campaign: {plan.name} is registered already (parent run {existing.record['parent_run_id']})")
            return existing
        raise UsageError(f"campaign {plan.name!r} is registered with another plan (sha256 "
                         f"{existing.record.get('plan_sha256', '?')[:12]}, this one {digest[:12]}): a registered plan is "
                         "frozen; a new plan is a new campaign (give it a new 'campaign' name)")
    if not plan.preregistered:
        raise UsageError(f"plan {plan_path}: preregistered: false describes runs trained before the plan; "
                         "`groove campaign report --plan` reads those, `register` takes a plan for runs not yet trained")
    commit = clean_commit(repo)
    for arm, files in plan.external.items():
        for f in files:
            if not (repo / f).is_file():
                raise UsageError(f"external.{arm}: {f}: no such file in the repository")
    sd, sd_source = spread_of(plan, lambda n: Campaign.find(n))
    p = plan.primary
    stated = power.statement(len(plan.seeds_of(p.a)), len(plan.seeds_of(p.b)), plan.smallest_effect, sd, p.alpha,
                             p.alternative)
    stated["sd_source"] = sd_source

    uri = tracking_uri or paths.default_tracking_uri()
    experiment = f"campaign-{plan.name}"
    d = Path(directory) if directory else paths.groove_home() / "campaigns" / plan.name
    d.mkdir(parents=True, exist_ok=True)
    rel_plan = _relative(Path(plan_path), repo)
    record = {"name": plan.name, "plan_file": rel_plan, "plan_sha256": digest, "commit": commit,
              "experiment": experiment, "power": stated}
    parent = _parent_run(uri, plan, Path(plan_path).read_text(), record, {})
    (d / "plan.yaml").write_bytes(Path(plan_path).read_bytes())
    write_json(d / "campaign.json", {**record, "parent_run_id": parent,
                                     "registered": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    campaign = Campaign(plan.name, d, uri)
    campaign.save_pointer()
    from services.campaign import provenance

    for arm, index in plan.external_runs:
        provenance.write_external(campaign, plan, arm, index, repo / plan.external[arm][index], repo)
    if plan.external:  # the copies of committed η files stay out of a commit of DIR (trained.json has their sha256)
        (d / ".gitignore").write_text("".join(f"runs/{arm}-*/eta_*.groove\n" for arm in plan.external))
    say(f"groove campaign: registered {plan.name} at {commit[:10]}: MLflow parent run {parent} "
        f"(experiment {experiment!r}); files in {d}")
    say(power_line(stated, p.alternative))
    return campaign


def _parent_run(uri: str, plan, plan_text: str, record: dict, extra_tags: dict) -> str:
    """The campaign's MLflow parent run: the plan, its sha256, the commit and the power."""
    from services import tracking

    if paths.sqlite_path(uri) is not None:
        paths.sqlite_path(uri).parent.mkdir(parents=True, exist_ok=True)
    client = tracking.connect(uri)
    p, stated, experiment = plan.primary, record["power"], record["experiment"]
    tags = {"groove.campaign": plan.name, "groove.kind": "campaign", "groove.plan_sha256": record["plan_sha256"],
            "groove.plan_file": record["plan_file"], **tracking.source_tags({"commit": record["commit"], "dirty": "false"}),
            "mlflow.note.content": plan.description or f"campaign {plan.name}", **extra_tags}
    params = {"arms": ",".join(plan.arms), "seeds": ",".join(map(str, plan.seeds)), "preset": plan.preset,
              "checkpoint": plan.checkpoint, "primary": p.label, "alpha": str(p.alpha),
              "smallest_effect": str(plan.smallest_effect), "sd": f"{stated['sd']:.4f}", "sets": ",".join(plan.sets)}
    try:
        db = paths.sqlite_path(uri)
        location = (db.parent / "mlartifacts" / experiment).as_uri() if db is not None else None
        parent = tracking.start_run(client, experiment, plan.name, tags, params, location)
        client.log_metric(parent, "campaign/planned_power", stated["power"])
        client.log_text(parent, plan_text, "plan.yaml")
        client.log_dict(parent, stated, "power.json")
    except RuntimeFailure:
        raise
    except Exception as e:
        raise RuntimeFailure(f"could not create the campaign's MLflow run in {uri}: {' '.join(str(e).split())[:200]}") \
            from None
    return parent


def restore_parent(campaign: Campaign, plan, say=print) -> str:
    """The parent run the campaign's runs hang under, recreated where the store that held it
    was lost (a new machine, a deleted ``mlflow.db``): the registration itself is
    ``campaign.json``, committed before the first run, so it stands; the new parent run
    carries the same plan, sha256, commit and power, names the run it replaces, and the
    replacement is written to ``parent_runs.json`` so the report states it."""
    from services import tracking

    current = campaign.parent_run_id
    db = paths.sqlite_path(campaign.tracking_uri)
    if db is not None:  # a fresh machine: the store's folder may not be there yet
        db.parent.mkdir(parents=True, exist_ok=True)
    client = tracking.connect(campaign.tracking_uri)
    try:
        client.get_run(current)
        return current
    except Exception:
        pass
    new = _parent_run(campaign.tracking_uri, plan, campaign.plan_file.read_text(), campaign.record,
                      {"groove.replaces_parent_run": current})
    history = layout.read_json(campaign.dir / "parent_runs.json", [])
    write_json(campaign.dir / "parent_runs.json", [*history, {"run_id": new, "replaces": current,
                                                               "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}])
    say(f"groove campaign: {campaign.name}: the parent run {current} is not in {campaign.tracking_uri} (its store was "
        f"lost); recreated from campaign.json as {new}, and the report says so")
    return new


def power_line(stated: dict, alternative: str) -> str:
    n = stated["seeds_for_80"]
    need = f"{n} seeds per arm would give 80 %" if n else "no number of seeds up to 100 per arm gives 80 %"
    return (f"groove campaign: power {stated['power']:.2f} at a difference of {stated['effect']:g} "
            f"({stated['runs'][0]} against {stated['runs'][1]} runs, SD {stated['sd']:.3f} {stated['sd_source']}, "
            f"{alternative}, α {stated['alpha']:g}); {need}")


def check_frozen(campaign: Campaign) -> None:
    """Refuse a campaign whose frozen plan, or the plan file it was registered from, changed."""
    record = campaign.record
    digest = record["plan_sha256"]
    if plan_mod.sha256(campaign.plan_file) != digest:
        raise UsageError(f"{campaign.plan_file} differs from the plan registered (sha256 {digest[:12]}): a registered "
                         "plan is frozen; register a new campaign")
    try:
        source = repo_root() / record["plan_file"]
    except UsageError:
        return
    if source.is_file() and plan_mod.sha256(source) != digest:
        raise UsageError(f"{record['plan_file']} was edited after campaign {campaign.name!r} was registered (sha256 "
                         f"{digest[:12]} → {plan_mod.sha256(source)[:12]}): a new plan is a new campaign")


def _relative(path: Path, repo: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(repo.resolve())) if path.is_relative_to(repo.resolve()) else path.name
