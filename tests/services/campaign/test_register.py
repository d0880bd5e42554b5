"""A campaign whose MLflow store was lost (a new machine) keeps its registration: the parent run
is recreated from the committed campaign.json, once, and the report names the replacement."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from services import tracking
from services.campaign import register, report
from services.campaign import plan as plan_mod
from services.campaign.layout import Campaign

HERE = Path(__file__).resolve().parent


def test_a_lost_parent_run_is_recreated_once_and_reported(tmp_path):
    d = tmp_path / "campaign"
    d.mkdir()
    shutil.copy(HERE / "smoke_plan.yaml", d / "plan.yaml")
    plan = plan_mod.load(d / "plan.yaml")
    lost = "0" * 32
    record = {"name": plan.name, "plan_file": "plan.yaml", "plan_sha256": plan_mod.sha256(d / "plan.yaml"),
              "commit": "a" * 40, "parent_run_id": lost, "experiment": f"campaign-{plan.name}",
              "power": {"runs": [2, 2], "effect": 0.1, "sd": 0.09, "alpha": 0.05, "power": 0.1}}
    (d / "campaign.json").write_text(json.dumps(record))
    uri = f"sqlite:///{tmp_path / 'fresh' / 'mlflow.db'}"  # a folder not made yet, as on a new machine
    c = Campaign(plan.name, d, uri)
    said = []
    new = register.restore_parent(c, plan, say=said.append)
    assert new != lost and c.parent_run_id == new and len(said) == 1 and lost in said[0]
    run = tracking.connect(uri).get_run(new)
    assert run.data.tags["groove.replaces_parent_run"] == lost
    assert run.data.tags["groove.plan_sha256"] == record["plan_sha256"]
    assert json.loads((d / "campaign.json").read_text())["parent_run_id"] == lost  # the registration stands
    assert register.restore_parent(c, plan, say=said.append) == new and len(said) == 1  # found, not made again
    found = [x for x in report.find_deviations(c, plan) if x["kind"] == "parent_run_recreated"]
    assert len(found) == 1 and lost in found[0]["text"] and new in found[0]["text"]


def test_an_external_eta_copy_is_made_again_from_its_committed_file_only_if_it_is_the_same(tmp_path):
    import hashlib

    import pytest

    from services.runtime.errors import RuntimeFailure

    repo, d = tmp_path / "repo", tmp_path / "campaign"
    (repo / "etas").mkdir(parents=True)
    (repo / "etas" / "a.groove").write_bytes(b"eta bytes")
    run = d / "runs" / "lpg_confirmation-0"
    run.mkdir(parents=True)
    digest = hashlib.sha256(b"eta bytes").hexdigest()
    (run / "trained.json").write_text(json.dumps({"external": True, "source_file": "etas/a.groove",
                                                  "eta": {"best": {"file": "eta_best.groove", "sha256": digest}}}))
    from services.campaign import provenance

    c = Campaign("c", d, "")
    assert provenance.restore_external(c, "lpg_confirmation", 0, repo).read_bytes() == b"eta bytes"
    (run / "eta_best.groove").unlink()
    (repo / "etas" / "a.groove").write_bytes(b"another eta")
    with pytest.raises(RuntimeFailure, match="not the η registered"):
        provenance.restore_external(c, "lpg_confirmation", 0, repo)


def test_a_score_file_names_its_eta_inside_the_campaign_not_by_a_machine_path(tmp_path):
    from services.campaign import provenance

    plan = plan_mod.load(HERE / "smoke_plan.yaml")
    c = Campaign(plan.name, tmp_path, "")
    f = c.score_file("lpg", 0, "dense", "best")
    f.parent.mkdir(parents=True)
    f.write_text(json.dumps({"checkpoint": "/some/machine/campaign/runs/lpg-0/eta_best.groove",
                             "source": {"eta_sha256": "ab" * 32}}))
    provenance.stamp_scores(c, plan, "lpg", 0, "c" * 40)
    assert json.loads(f.read_text())["checkpoint"] == "runs/lpg-0/eta_best.groove"
