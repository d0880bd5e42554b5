"""What a campaign writes when a job of one of its runs succeeds: the run's record
(``trained.json``) after training, and each score's provenance after scoring.

``trained.json`` is read back from the run's own MLflow record (found by its campaign, arm
and seed tags) and its checkpoint's meta: the run id, the config it trained with, and the
logged series the deviation finder reads (`deviations`), with the jobs behind the run.
Each score file gets a ``source``: arm, seed, run id, checkpoint, meta-step, the η file and
its sha256, and the training and scoring commits (both the registered one: the campaign
trains and scores from that commit's tree).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from services.campaign import layout
from services.campaign.layout import Campaign, write_json
from services.campaign.plan import Plan
from services.runtime.errors import RuntimeFailure

SERIES = {"validation_iqm": "validation/gridworld_iqm", "grad_norm": "meta/grad_norm"}


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def find_run(client, experiment: str, campaign: str, arm: str, seed: int):
    """The newest MLflow run of this (campaign, arm, seed), or None."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], f"tags.campaign = '{campaign}' and tags.arm = '{arm}' and "
                              f"tags.seed = '{seed}'", order_by=["attributes.start_time DESC"], max_results=5)
    return runs[0] if runs else None


def write_trained(c: Campaign, plan: Plan, arm: str, seed: int, commit: str) -> dict:
    from services import checkpoints, tracking

    client = tracking.connect(c.tracking_uri)
    meta = checkpoints.Checkpointer(c.checkpoint_dir(arm, seed)).latest_meta()
    run_id = meta["run_id"]
    hist = {k: sorted([m.step, m.value, m.timestamp] for m in client.get_metric_history(run_id, key))
            for k, key in SERIES.items()}
    run = client.get_run(run_id)
    record = {"arm": arm, "seed": seed, "run": layout.run_name(arm, seed), "run_id": run_id,
              "experiment": c.record["experiment"], "status": run.info.status, "train_commit": commit,
              "code_commit_tag": run.data.tags.get("groove.git_commit") or run.data.tags.get("mlflow.source.git.commit"),
              "started_ms": run.info.start_time, "ended_ms": run.info.end_time,
              "config": meta["config"], "curves": hist, "eta": {}}
    write_json(c.run_dir(arm, seed) / "trained.json", record)
    return record


def write_external(c: Campaign, plan: Plan, arm: str, index: int, source: Path, repo: Path) -> None:
    """An external η: copied into the campaign as this (arm, index)'s η of the plan's checkpoint rule."""
    d = c.run_dir(arm, index)
    d.mkdir(parents=True, exist_ok=True)
    eta = d / f"eta_{plan.checkpoint}.groove"
    eta.write_bytes(source.read_bytes())
    rel = str(source.resolve().relative_to(repo.resolve())) if source.resolve().is_relative_to(repo.resolve()) else source.name
    write_json(d / "trained.json", {"arm": arm, "seed": index, "run": layout.run_name(arm, index), "external": True,
                                    "source_file": rel, "eta": {plan.checkpoint: {"file": eta.name, "sha256": sha256(eta)}}})


def restore_external(c: Campaign, arm: str, index: int, repo: Path) -> Path:
    """The copy of an external η, made again from its committed file where a fresh checkout
    lacks it (copies are not committed): refused unless its sha256 is the one registered."""
    record = c.trained(arm, index)
    which, entry = next(iter(record["eta"].items()))
    eta = c.run_dir(arm, index) / entry["file"]
    if not eta.exists():
        source = repo / record["source_file"]
        if not source.is_file() or sha256(source) != entry["sha256"]:
            raise RuntimeFailure(f"{layout.run_name(arm, index)}: {record['source_file']} is missing or is not the η "
                                 f"registered (sha256 {entry['sha256'][:12]})")
        tmp = eta.with_name(eta.name + ".tmp")
        tmp.write_bytes(source.read_bytes())
        tmp.replace(eta)
    return eta


def stamp_scores(c: Campaign, plan: Plan, arm: str, seed: int, commit: str) -> None:
    from groove_core import portable

    d = c.run_dir(arm, seed)
    record = c.trained(arm, seed) or {}
    for which in ("best", "last"):
        eta = d / f"eta_{which}.groove"
        if eta.exists():
            record.setdefault("eta", {})[which] = {"file": eta.name, "sha256": sha256(eta), "bytes": eta.stat().st_size}
    write_json(d / "trained.json", record)
    for set_name in plan.sets:
        for which in ("best", "last"):
            f = c.score_file(arm, seed, set_name, which)
            if not f.exists():
                continue
            data = json.loads(f.read_text())
            if Path(str(data.get("checkpoint", ""))).is_absolute():
                # the η file as the scoring job named it, a path of that machine: named in the
                # campaign's folder instead, as committed
                data["checkpoint"] = f"runs/{layout.run_name(arm, seed)}/{Path(data['checkpoint']).name}"
                write_json(f, data)
            if isinstance(data.get("source"), dict) and data["source"].get("eta_sha256"):
                continue
            eta = d / f"eta_{which}.groove"
            info = portable.read_eta_file(eta)[0].get("source") or {}
            data["source"] = {"arm": arm, "run": layout.run_name(arm, seed), "seed": seed,
                              "run_id": record.get("run_id"), "checkpoint": which,
                              "step": info.get("step", (data.get("source") or {}).get("step")),
                              "eta_file": eta.name, "eta_sha256": sha256(eta), "train_commit": record.get(
                                  "train_commit", "external"), "score_commit": commit,
                              **({"external_file": record["source_file"]} if record.get("external") else {})}
            data["set"], data["levels"] = set_name, plan.sets[set_name].levels
            write_json(f, data)
