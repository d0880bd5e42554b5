"""`groove compare` on synthetic metatest JSON files: grouping of runs into methods,
aggregates against hand-computed values, task wins, the figure, one-line errors."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from PIL import Image

from services.cli import compare as cli_compare
from services.cli import main
from cli_checks import one_line_error


def result(method, scores: dict[str, list[float | None]], suite="minatar", updates=100):
    return {
        "suite": suite,
        "checkpoint": None,
        "method": method,
        "envs": {k: {"returns": [0.0] * len(v), "normalized": v, "curve": []} for k, v in scores.items()},
        "aggregate": {},
        "updates": updates,
        "num_envs": 64,
        "eval_episodes": 64,
    }


def write(tmp_path, name, payload):
    path = tmp_path / name
    path.write_text(json.dumps(payload))
    return str(path)


def cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["compare", *argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def files(tmp_path):
    # GROOVE over two meta-training seeds (2 agent seeds each) and LPG over one (4 seeds).
    # Per task means: groove a 1.0, b 0.5, c 2.0; lpg a 0.5, b 0.5, c 1.0.
    g1 = result("groove", {"a": [1.0, 1.0], "b": [0.4, 0.6], "c": [2.0, 2.0], "z": [1.0, 1.0]})
    g2 = result("groove", {"a": [0.9, 1.1], "b": [0.5, 0.5], "c": [2.0, 2.0]})
    lpg = result("lpg", {"a": [0.5, 0.5, 0.5, 0.5], "b": [0.5, 0.5, 0.5, 0.5], "c": [1.0, 1.0, 1.0, 1.0]})
    return [write(tmp_path, "g1.json", g1), write(tmp_path, "g2.json", g2), write(tmp_path, "lpg.json", lpg)]


def test_compare_groups_runs_and_matches_hand_computation(files, tmp_path):
    png, out_json = tmp_path / "cmp.png", tmp_path / "cmp.json"
    code, out, err = cli(*files, "--out", str(png), "--json", str(out_json))
    assert code == 0, err
    c = json.loads(out_json.read_text())["minatar"]
    assert c["tasks"] == ["a", "b", "c"]  # "z" is not in every input
    g, lp = c["methods"]["groove"], c["methods"]["lpg"]
    assert (g["runs"], g["seeds"], lp["runs"], lp["seeds"]) == (2, 4, 1, 4)
    np.testing.assert_allclose(g["per_task"], [1.0, 0.5, 2.0])
    assert g["mean"] == pytest.approx(3.5 / 3)
    assert lp["mean"] == pytest.approx(2.0 / 3) and lp["median"] == pytest.approx(0.5)
    assert lp["optimality_gap"] == pytest.approx((0.5 + 0.5 + 0.0) / 3)
    assert lp["mean_ci"] == pytest.approx([2.0 / 3, 2.0 / 3])  # no spread within tasks: a point interval
    assert c["wins"]["groove vs lpg"] == {"wins": 2, "ties": 1, "of": 3}
    assert c["wins"]["lpg vs groove"] == {"wins": 0, "ties": 1, "of": 3}
    assert "groove beats lpg on 2 of 3 tasks (ties 1)" in out
    assert "iqm" in out and "optimality_gap" in out
    assert Image.open(png).size[0] > 300


def test_labels_override_methods_and_suite_all_files(tmp_path):
    both = {"minatar": result("x", {"a": [1.0, 2.0]}), "gridworld": result("x", {"l": [0.5, 0.7]}, suite="gridworld")}
    other = {"minatar": result("x", {"a": [0.0, 1.0]}), "gridworld": result("x", {"l": [0.1, 0.2]}, suite="gridworld")}
    f1, f2 = write(tmp_path, "one.json", both), write(tmp_path, "two.json", other)
    png = tmp_path / "c.png"
    code, out, err = cli(f1, f2, "--labels", "new,old", "--out", str(png))
    assert code == 0, err
    assert (tmp_path / "c_minatar.png").exists() and (tmp_path / "c_gridworld.png").exists()
    assert "new beats old on 1 of 1 tasks" in out
    code, out, err = cli(f1, f2, "--labels", "new,old", "--suite", "gridworld", "--out", str(png))
    assert code == 0 and png.exists() and "minatar" not in out


def test_unnormalisable_tasks_are_left_out_for_everyone(tmp_path):
    a = write(tmp_path, "a.json", result("a", {"t1": [1.0], "t2": [None]}))
    b = write(tmp_path, "b.json", result("b", {"t1": [0.5], "t2": [0.9]}))
    c = cli_compare.compare_suite(cli_compare.group([cli_compare.load_input(a), cli_compare.load_input(b)], None)["minatar"],
                                  reps=100)
    assert c["tasks"] == ["t1"] and c["dropped_tasks"] == ["t2"]


def test_mixed_budgets_warn(tmp_path):
    a = write(tmp_path, "a.json", result("a", {"t": [1.0, 1.0]}, updates=10))
    b = write(tmp_path, "b.json", result("b", {"t": [0.5, 0.5]}, updates=20))
    code, _, err = cli(a, b, "--out", str(tmp_path / "x.png"))
    assert code == 0 and "different budgets" in err


@pytest.mark.parametrize("make_argv, message", [
    (lambda f, t: [f[0]], "at least two"),
    (lambda f, t: [f[0], f[1], "--labels", "a"], "one per input"),
    (lambda f, t: [f[0], str(t / "missing.json")], "no such file"),
    (lambda f, t: [f[0], f[1]], "two or more methods"),  # both are groove
    (lambda f, t: [f[0], f[2], "--out", str(t / "no" / "x.png")], "does not exist"),
])
def test_errors_are_one_line_exit_2(files, tmp_path, make_argv, message):
    code, out, err = cli(*make_argv(files, tmp_path))
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("groove: error: ") and message in lines[0]


def test_not_a_result_and_no_shared_task(tmp_path):
    junk = write(tmp_path, "junk.json", {"hello": 1})
    a = write(tmp_path, "a.json", result("a", {"t1": [1.0]}))
    b = write(tmp_path, "b.json", result("b", {"t2": [1.0]}))
    code, _, err = cli(junk, a)
    assert code == 2 and "not a groove metatest result" in err
    code, _, err = cli(a, b, "--out", str(tmp_path / "x.png"))
    assert code == 2 and "share no environment" in err


def test_results_group_by_their_arm_and_runs_are_compared_as_runs(tmp_path):
    # The first campaign's files all said method "lpg"; the arm in their source decides.
    def run(arm, offset):
        r = result("lpg", {t: [offset + i * 0.1, offset + i * 0.1] for i, t in enumerate("abcd")})
        r["source"] = {"arm": arm, "run": f"{arm}-{offset}"}
        return r

    paths = [write(tmp_path, f"{arm}{k}.json", run(arm, off))
             for arm, offsets in (("groove", (1.0, 1.2)), ("lpg", (0.2, 0.4))) for k, off in enumerate(offsets)]
    out_json = tmp_path / "c.json"
    code, out, err = cli(*paths, "--out", str(tmp_path / "c.png"), "--json", str(out_json))
    assert code == 0, err
    c = json.loads(out_json.read_text())["minatar"]
    assert set(c["methods"]) == {"groove", "lpg"} and c["methods"]["groove"]["runs"] == 2
    between = c["between_runs"]
    assert between["arms"] == ["groove", "lpg"]
    assert between["a"]["iqm_per_run"] == pytest.approx([1.15, 1.35])
    d = between["difference"]["iqm"]
    # IQM over all 8 (run, task) scores: groove's middle four 1.2, 1.2, 1.3, 1.3; lpg's 0.4, 0.4, 0.5, 0.5.
    assert d["value"] == pytest.approx(1.25 - 0.45)
    # 2 against 2 fully apart: the smallest exact p, 1 / C(4, 2).
    assert d["permutation"]["p"] == pytest.approx(1 / 6) and d["permutation"]["exact"]
    assert "between runs (2 against 2" in out and "permutation p = 0.1667" in out


def test_one_seed_prints_no_interval(tmp_path):
    a = write(tmp_path, "a.json", result("groove", {"a": [1.0], "b": [0.5]}))
    b = write(tmp_path, "b.json", result("lpg", {"a": [0.5], "b": [0.5]}))
    code, out, err = cli(a, b, "--out", str(tmp_path / "c.png"))
    assert code == 0, err
    assert "n/a (1 seed)" in out and "[ 0.750" not in out


def test_optimal_normalisation_and_run_level_panels(tmp_path):
    # Grid-World results carry both normalisations; --normalisation optimal reads the DP one, and
    # with two runs per method each method's run-level aggregates are kept for the figure.
    def run(arm, a2c, opt):
        r = result(arm, {t: [a2c + i, a2c + i] for i, t in enumerate("ab")}, suite="gridworld")
        for i, t in enumerate("ab"):
            r["envs"][t]["normalized_optimal"] = [opt + 0.1 * i, opt + 0.1 * i]
        return r

    paths = [write(tmp_path, f"{arm}{k}.json", run(arm, a2c, opt))
             for arm, runs in (("groove", ((2.0, 0.6), (3.0, 0.8))), ("lpg", ((1.0, 0.2), (1.5, 0.4))))
             for k, (a2c, opt) in enumerate(runs)]
    out_json, png = tmp_path / "c.json", tmp_path / "c.png"
    code, out, err = cli(*paths, "--normalisation", "optimal", "--out", str(png), "--json", str(out_json))
    assert code == 0, err
    c = json.loads(out_json.read_text())["gridworld"]
    assert c["normalizer"] == "optimal" and "optimal-normalised" in out
    assert c["run_level"]["groove"]["mean_per_run"] == pytest.approx([0.65, 0.85])
    assert c["run_level"]["lpg"]["mean"] == pytest.approx(0.35)
    assert c["between_runs"]["difference"]["mean"]["value"] == pytest.approx(0.75 - 0.35)
    assert Image.open(png).size[0] > 300
    code, _, err = cli(*paths, "--out", str(png), "--json", str(out_json))  # the results' own: A2C's
    assert code == 0, err
    assert json.loads(out_json.read_text())["gridworld"]["run_level"]["groove"]["mean"] == pytest.approx(3.0)


def test_optimal_normalisation_needs_grid_world_results(files, tmp_path):
    code, out, err = cli(files[0], files[2], "--normalisation", "optimal", "--out", str(tmp_path / "x.png"))
    assert code == 2 and out == ""
    assert "only Grid-World results carry the optimal normalisation" in one_line_error(err)


def test_the_normalisation_choices_are_the_keys_results_carry():
    from services.metatest import SCORE_KEYS

    assert cli_compare.NORMALISATIONS == tuple(SCORE_KEYS)
