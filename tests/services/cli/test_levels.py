"""`groove levels show|optimal`, run in-process through the real entry point."""

from __future__ import annotations

import json

import jax
import pytest
from PIL import Image

from groove_core.envs import render
from groove_core.envs.levels import handcrafted_level, sample_level
from groove_core.envs.optimal import optimal_return
from groove_core.evaluation import level_sets
from cli_checks import one_json_line, one_line_error, run_cli


def run(capsys, *argv):
    return run_cli(capsys, "levels", *argv)


def test_optimal_of_a_handcrafted_level(capsys):
    code, out, err = run(capsys, "optimal", "dense", "--seed", "2")
    assert code == 0, err
    got = one_json_line(out)
    assert got["level"] == "dense" and got["seed"] == 2
    want = float(jax.jit(optimal_return)(handcrafted_level("dense", 2)))
    assert got["optimal_return"] == pytest.approx(want, rel=1e-6)
    code, out, _ = run(capsys, "optimal", "sparse")
    assert code == 0 and one_json_line(out) == {"level": "sparse", "seed": 0, "optimal_return": pytest.approx(1.0)}


def test_optimal_of_random_levels(capsys):
    code, out, _ = run(capsys, "optimal", "random:3")
    assert code == 0
    a = one_json_line(out)
    assert a["seed"] == 3 and a["level"] == "random:3"
    code, out, _ = run(capsys, "optimal", "random", "--seed", "3")
    b = one_json_line(out)
    assert code == 0 and b["seed"] == 3 and b["optimal_return"] == a["optimal_return"]
    want = float(jax.jit(optimal_return)(sample_level(jax.random.PRNGKey(3))))
    assert a["optimal_return"] == pytest.approx(want, rel=1e-6)


def test_show_writes_a_png(capsys, tmp_path):
    png = tmp_path / "long.png"
    code, out, err = run(capsys, "show", "long", "--seed", "1", "--png", str(png))
    assert code == 0, err
    assert one_json_line(out) == {"level": "long", "seed": 1, "png": str(png), "svg": str(png.with_suffix(".svg"))}
    assert png.with_suffix(".svg").read_text().startswith("<svg")
    img = Image.open(png)
    assert img.format == "PNG" and img.size == render.render_level(handcrafted_level("long", 1)).size
    code, out, _ = run(capsys, "show", "random:5", "--png", str(tmp_path / "r.png"))
    assert code == 0 and (tmp_path / "r.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "argv, words",
    [
        (["optimal", "nope"], "unknown level 'nope'"),
        (["show", "nope", "--png", "x.png"], "unknown level 'nope'"),
        (["optimal", "random:abc"], "random:SEED"),
        (["optimal", "dense", "--seed", "-1"], "out of range"),
        (["optimal", "random:3", "--seed", "4"], "contradicts"),
        (["optimal", "maze_g1_007", "--seed", "4"], "--seed does not apply"),
        (["optimal", "dense", "--seed", "x"], "invalid int value"),
        (["show", "dense"], "--png"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_usage_errors_are_one_line_exit_2(capsys, tmp_path, monkeypatch, argv, words):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert words in one_line_error(err)
    assert out == "" and list(tmp_path.iterdir()) == []


def test_impossible_png_paths_are_caught_before_work(capsys, tmp_path):
    code, out, err = run(capsys, "show", "dense", "--png", str(tmp_path / "missing" / "x.png"))
    assert code == 2 and "does not exist" in one_line_error(err) and out == ""
    code, out, err = run(capsys, "show", "dense", "--png", str(tmp_path))
    assert code == 2 and "is a directory" in one_line_error(err)
    assert list(tmp_path.iterdir()) == []


def test_a_failed_write_is_a_runtime_failure(capsys, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(render, "render_level", refuse)
    code, out, err = run(capsys, "show", "dense", "--png", str(tmp_path / "x.png"))
    assert code == 1 and "could not write" in one_line_error(err) and out == ""


def test_show_writes_the_layout_as_json(capsys, tmp_path):
    out_file = tmp_path / "longer.json"
    code, out, err = run(capsys, "show", "longer", "--seed", "3", "--json", str(out_file))
    assert code == 0, err
    assert one_json_line(out) == {"level": "longer", "seed": 3, "json": str(out_file)}
    d = json.loads(out_file.read_text())
    assert {"height", "width", "walls", "start", "max_steps", "lifetime", "objects"} <= set(d)
    assert d["height"] == d["width"] == 9 and len(d["walls"]) == 9 and all(len(r) == 9 for r in d["walls"])
    # Longer Horizon's wall: column 4 except rows 1 and 7.
    assert [r for r in range(9) if d["walls"][r][4]] == [0, 2, 3, 4, 5, 6, 8]
    assert d["max_steps"] == 2000 and d["lifetime"] == 2500 and len(d["objects"]) == 7
    cells = [tuple(o["cell"]) for o in d["objects"]] + [tuple(d["start"])]
    assert len(set(cells)) == 8 and all(d["walls"][r][c] == 0 for r, c in cells)
    assert {o["reward"] for o in d["objects"]} == {1.0, -1.0}
    assert set(d["objects"][0]) == {"cell", "reward", "p_terminate", "p_respawn"}


def test_meta_test_levels_are_the_ones_metatest_scores(capsys, tmp_path):
    # The mazes and held-out levels a result names can be drawn and solved by the same name.
    out_file = tmp_path / "maze.json"
    code, out, err = run(capsys, "show", "maze_g1_007", "--json", str(out_file))
    assert code == 0, err
    assert one_json_line(out) == {"level": "maze_g1_007", "seed": None, "json": str(out_file)}
    d = json.loads(out_file.read_text())
    assert d["height"] == d["width"] == 13 and d["lifetime"] == 1000
    walls = sum(map(sum, d["walls"]))
    assert 0.4 < walls / 169 < 0.7  # a maze, not an open grid
    code, out, _ = run(capsys, "show", "openmaze_g1_007", "--json", str(out_file))
    assert code == 0 and sum(map(sum, json.loads(out_file.read_text())["walls"])) == 0
    code, out, _ = run(capsys, "optimal", "heldout_012")
    want = float(jax.jit(optimal_return)(level_sets.gridworld_level("heldout_012")))
    assert code == 0 and one_json_line(out) == {"level": "heldout_012", "seed": None,
                                                "optimal_return": pytest.approx(want, rel=1e-6)}
