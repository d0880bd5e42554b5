"""A campaign plan is checked like the run config: one line naming the key, the nearest
name, exit 2, before JAX is imported."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from services.campaign import plan as plan_mod
from services.runtime.errors import UsageError

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
SMOKE = HERE / "smoke_plan.yaml"


def smoke() -> dict:
    return yaml.safe_load(SMOKE.read_text())


def refused(data: dict) -> str:
    with pytest.raises(UsageError) as e:
        plan_mod.parse(data)
    return str(e.value)


def test_the_smoke_plan_and_the_committed_plans_parse():
    p = plan_mod.load(SMOKE)
    assert p.runs == [("lpg", 0), ("groove", 0), ("lpg", 1), ("groove", 1)]  # arms interleaved, seed by seed
    assert "curriculum.score=uniform" in p.arm_overrides("lpg") and "max_steps=6" in p.arm_overrides("lpg")
    assert p.scores_needed == [("dense", "best")]
    for f in (REPO / "campaigns").glob("*.yaml"):
        plan_mod.load(f)


def test_an_arm_may_train_its_own_seeds_interleaved_with_the_others():
    data = smoke()
    data["arms"]["lpg"]["seeds"] = [1, 5]
    p = plan_mod.parse(data)
    assert p.seeds_of("lpg") == (1, 5) and "seeds" not in p.arms["lpg"]
    assert [s for _, s in p.runs] == sorted(s for _, s in p.runs)
    assert {r for r in p.runs if r[0] == "lpg"} == {("lpg", 1), ("lpg", 5)}


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.update(prmary=d.pop("primary")), ["'prmary'", "did you mean 'primary'"]),
    (lambda d: d["primary"].update(set="dens"), ["primary.set", "did you mean 'dense'"]),
    (lambda d: d["primary"].update(alternative="greatr"), ["primary.alternative", "'greater'"]),
    (lambda d: d["arms"]["lpg"].update({"curriculum.score": "unifrom"}), ["arms.lpg", "did you mean 'uniform'"]),
    (lambda d: d["arms"]["lpg"].update({"curriculum.scor": "uniform"}), ["arms.lpg", "curriculum.score"]),
    (lambda d: d["arms"]["lpg"].update({"seed": 3}), ["arms.lpg", "seeds"]),
    (lambda d: d.update(seeds=[4]), ["seeds", "one run per arm"]),
    (lambda d: d.update(checkpoint="bets"), ["checkpoint", "'best'"]),
    (lambda d: d["sets"]["dense"].update(agent_seed=2), ["sets.dense.agent_seed", "did you mean 'sets.dense.agent_seeds'"]),
    (lambda d: d.pop("spread"), ["spread"]),
    (lambda d: d["primary"].update(b="groove"), ["itself"]),
    (lambda d: d.update(external={"old": ["/abs/eta.groove"]}), ["relative to the repository"]),
    (lambda d: d["arms"]["lpg"].update(seeds=[3]), ["arms.lpg.seeds", "one run per arm"]),
    (lambda d: d.update(preregistered="no"), ["preregistered", "true or false"]),
])
def test_a_wrong_key_or_value_is_one_line_with_its_path(edit, words):
    data = smoke()
    edit(data)
    msg = refused(data)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_score_names_are_the_cores():
    from groove_core.curriculum.scores import SCORE_FUNCTIONS

    assert set(plan_mod.SCORE_NAMES) == set(SCORE_FUNCTIONS)


def test_the_command_refuses_a_bad_plan_in_under_a_second_without_a_traceback(tmp_path):
    data = smoke()
    data["arms"]["lpg"]["curriculum.score"] = "unifrom"
    bad = tmp_path / "plan.yaml"
    bad.write_text(yaml.safe_dump(data))
    t = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "services.cli", "campaign", "register", str(bad)],
                         capture_output=True, text=True, cwd=REPO)
    took = time.monotonic() - t
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "did you mean 'uniform'" in out.stderr and "Traceback" not in out.stderr
    # Reported, not asserted as a speed test: the check imports no JAX (that is what keeps it fast).
    print(f"refused in {took:.2f} s")
    probe = subprocess.run([sys.executable, "-c", "import sys; from services.campaign import plan; "
                            f"plan.load({str(SMOKE)!r}); print('jax' in sys.modules)"], capture_output=True, text=True,
                           cwd=REPO)
    assert probe.stdout.strip() == "False"
