"""The report reproduces the committed GROOVE-vs-LPG confirmation from its plan, and finds its
deviations from the runs' own records."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from services.campaign import deviations, report
from services.campaign import plan as plan_mod
from services.campaign.layout import Campaign

REPO = Path(__file__).resolve().parents[3]
CONFIRM = REPO / "docs" / "results" / "groove_vs_lpg" / "confirm"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("confirm")
    shutil.copytree(CONFIRM / "runs", d / "runs")
    plan = plan_mod.load(REPO / "campaigns" / "groove_vs_lpg_confirmation.yaml")
    return report.build(Campaign(plan.name, d, ""), plan, {}), plan


def test_the_confirmation_reproduces_from_its_plan(built):
    r, _ = built
    p = r["primary"]
    assert [round(x, 3) for x in p["arms"]["groove"]["per_run"]] == [0.328, 0.132, 0.203, 0.134, 0.079]
    assert [round(x, 3) for x in p["arms"]["lpg"]["per_run"]] == [0.136, 0.080, 0.207, 0.076, 0.269]
    assert p["permutation"]["p"] == pytest.approx(0.4008, abs=1e-4)  # 101 of 252 splits
    assert p["welch"]["p"] == pytest.approx(0.356, abs=1e-3)
    # the outcome is defined on the mean per-run IQM difference, as the pre-registration says
    assert p["difference"] == pytest.approx(0.0217, abs=1e-3)
    assert r["outcome"] == "inconclusive"


def test_the_deviations_the_text_left_out_are_found(built):
    r, _ = built
    found = {(d["run"], d["kind"]): d for d in r["deviations"]}
    assert found[("lpg-6", "lost_validation")]["steps"] == [600]
    assert found[("lpg-6", "logged_twice")]["steps"] == [[651, 680]]
    assert found[("groove-5", "lost_validation")]["steps"] == [0, 200]
    assert found[("groove-5", "logged_twice")]["steps"] == [[301, 337]]
    assert {run for run, _ in found} == {"lpg-6", "groove-5"}


def test_a_missing_run_makes_the_outcome_the_plans_incomplete(tmp_path):
    shutil.copytree(CONFIRM / "runs", tmp_path / "runs")
    (tmp_path / "runs" / "lpg-7" / "mazes64.best.json").unlink()
    plan = plan_mod.load(REPO / "campaigns" / "groove_vs_lpg_confirmation.yaml")
    r = report.build(Campaign(plan.name, tmp_path, ""), plan, {})
    assert r["outcome"] == "incomplete" and "lpg-7" in r["why"]
    assert any(d["run"] == "lpg-7" and d["kind"] == "missing_scores" for d in r["deviations"])
    md = report.markdown(r, plan)
    assert "incomplete" in md and "lpg-7" in md


def test_holm_and_bonferroni():
    assert report.adjust([0.01, 0.04, None, 0.03], "bonferroni") == [0.03, 0.12, None, 0.09]
    assert report.adjust([0.01, 0.04, 0.03], "holm") == pytest.approx([0.03, 0.06, 0.06])
    assert report.adjust([0.2, 0.01], "none") == [0.2, 0.01]


def test_a_validation_redone_after_a_resume_is_found():
    # steps 0-9 logged, the run dies at 9 with step 5's validation pending, resumes from 5:
    # steps 6-9 logged again, then step 5's validation arrives.
    grad = [[s, 0.0, 1000 + s] for s in range(10)] + [[s, 0.0, 2000 + s] for s in range(6, 12)]
    val = [[0, 0.1, 1001], [5, 0.2, 2010]]
    rec = {"curves": {"grad_norm": grad, "validation_iqm": val}, "config": {"max_steps": 11, "metatest_every": 5}}
    kinds = {d["kind"]: d for d in deviations.run_deviations(rec, [])}
    assert kinds["redone_validation"]["steps"] == [5]
    assert kinds["lost_validation"]["steps"] == [10]
    assert kinds["logged_twice"]["steps"] == [[6, 9]]


def test_resumes_and_failures_come_from_the_jobs():
    attempts = [{"kind": "train", "status": "LOST"}, {"kind": "resume", "status": "FAILED", "message": "boom"},
                {"kind": "resume", "status": "SUCCEEDED"}]
    kinds = {d["kind"]: d for d in deviations.attempt_deviations(attempts)}
    assert kinds["resumed"]["count"] == 2 and "cluster went away" in kinds["resumed"]["text"]
    assert kinds["retried"]["count"] == 1 and "boom" in kinds["retried"]["text"]


def _study(plan_file: str, *dirs: str):
    plan = plan_mod.load(REPO / "campaigns" / plan_file)
    more = tuple(REPO / "docs" / "results" / "groove_vs_lpg" / d for d in dirs)
    return report.build(Campaign(plan.name, more[0], "", more[1:]), plan, {}), plan


def test_the_exploratory_studies_reproduce_from_their_plans_and_confirm_nothing():
    """L1's +0.194 over GROOVE at p 0.036 (3 against 5 runs, two-sided) and the capacity-160 arm's
    −0.017 at p 0.964, as the deleted fidelity script computed them; neither plan was written
    before its runs, so neither outcome is called confirmed."""
    r, plan = _study("fidelity_scores.yaml", "fidelity2", "confirm")
    p = r["primary"]
    assert [round(x, 4) for x in p["arms"]["l1"]["per_run"]] == [0.4202, 0.3531, 0.3356]
    assert p["difference"] == pytest.approx(0.19445, abs=1e-4) and p["permutation"]["p"] == pytest.approx(2 / 56)
    assert r["outcome"].startswith("exploratory") and "confirmed" not in r["outcome"]
    pvl = next(e for e in r["exploratory"] if e["a"] == "pvl" and e["b"] == "groove" and e["set"] == "mazes64")
    assert pvl["permutation"]["p"] == pytest.approx(18 / 56)
    r, _ = _study("fidelity_cap160.yaml", "fidelity", "confirm")
    assert r["primary"]["difference"] == pytest.approx(-0.01674, abs=1e-4)
    assert r["primary"]["permutation"]["p"] == pytest.approx(54 / 56)
    assert ("groove_cap160-4", "lost_validation") in {(d["run"], d["kind"]) for d in r["deviations"]}
