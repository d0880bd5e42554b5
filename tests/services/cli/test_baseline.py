"""`groove baseline`, run in-process through the real entry point."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.envs.levels import handcrafted_level
from groove_core.envs.optimal import optimal_return
from groove_core.evaluation.train import make_train_batch
from groove_core.rules.a2c import A2C
from cli_checks import one_json_line, one_line_error, run_cli

KEYS = {"env", "level_seed", "algo", "seeds", "updates", "returns", "mean_return", "optimal_return", "random_policy_return"}


def run(capsys, *argv):
    return run_cli(capsys, "baseline", *argv)


def test_a2c_baseline_matches_the_library_and_writes_json(capsys, tmp_path):
    out_file = tmp_path / "a2c.json"
    code, out, err = run(capsys, "--algo", "a2c", "--env", "gridworld:sparse", "--seeds", "2", "--updates", "30",
                         "--seed", "3", "--json", str(out_file))
    assert code == 0, err
    got = one_json_line(out)
    assert set(got) == KEYS
    assert json.loads(out_file.read_text()) == got
    assert (got["env"], got["level_seed"], got["algo"], got["seeds"], got["updates"]) == ("gridworld:sparse", 3, "a2c", 2, 30)
    level = handcrafted_level("sparse", 3)
    assert got["optimal_return"] == pytest.approx(float(optimal_return(level)))
    # Seeds 0 and 1 of the padded-table agent, trained in one jit: the CLI's chunked run
    # on its level-sized table is the same computation.
    env = GridWorld("tabular")
    levels = jax.tree.map(lambda x: jnp.stack([x, x]), level)
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    want = make_train_batch(env, make_agent("tabular", env), A2C(), 30)(keys, levels)
    assert got["returns"] == pytest.approx([float(r) for r in want.final_return], rel=1e-5)
    assert got["mean_return"] == pytest.approx(sum(got["returns"]) / 2)
    assert got["random_policy_return"] == pytest.approx(float(jnp.mean(want.random_return)), rel=1e-5)


def test_ppo_baseline_on_a_random_level(capsys):
    code, out, err = run(capsys, "--algo", "ppo", "--env", "gridworld:random:4", "--seeds", "1", "--updates", "3")
    assert code == 0, err
    got = one_json_line(out)
    assert got["algo"] == "ppo" and got["level_seed"] == 4 and len(got["returns"]) == 1
    assert got["random_policy_return"] <= got["optimal_return"] + 0.1 + 0.05 * abs(got["optimal_return"])


@pytest.mark.slow  # 42 s here (eight layouts); a random level's baseline stays in the default suite
def test_a_handcrafted_level_is_trained_on_eight_layouts_by_default(capsys):
    code, out, err = run(capsys, "--algo", "a2c", "--env", "gridworld:long", "--seeds", "1", "--updates", "3")
    assert code == 0, err
    got = one_json_line(out)
    assert [x["level_seed"] for x in got["layouts"]] == list(range(8))
    means = [x["mean_return"] for x in got["layouts"]]
    assert got["mean_return"] == pytest.approx(sum(means) / 8)
    assert got["layout_spread"]["min"] == pytest.approx(min(means)) and got["layout_spread"]["max"] == pytest.approx(max(means))
    opts = [x["optimal_return"] for x in got["layouts"]]
    assert len(set(round(o, 4) for o in opts)) > 1  # the layouts are different levels
    for x in got["layouts"]:
        assert x["optimal_return"] == pytest.approx(float(optimal_return(handcrafted_level("long", x["level_seed"]))), rel=1e-5)
    code, out, _ = run(capsys, "--algo", "a2c", "--env", "gridworld:long", "--seeds", "1", "--updates", "3", "--layouts", "2")
    assert code == 0 and len(one_json_line(out)["layouts"]) == 2


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--algo", "sac", "--env", "gridworld:sparse"], "invalid choice"),
        (["--env", "gridworld:sparse"], "--algo"),
        (["--algo", "a2c", "--env", "sparse"], "gridworld:NAME"),
        (["--algo", "a2c", "--env", "gridworld:"], "gridworld:NAME"),
        (["--algo", "a2c", "--env", "minatar:breakout"], "gridworld:NAME"),
        (["--algo", "a2c", "--env", "gridworld:nope"], "unknown level"),
        (["--algo", "a2c", "--env", "gridworld:random:x"], "integer SEED"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--seeds", "0"], "--seeds must be positive"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--seeds", "two"], "invalid int"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--updates", "0"], "--updates must be positive"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--seed", "-1"], "out of range"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--json", "/nonexistent/dir/x.json"], "does not exist"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--layouts", "0"], "--layouts must be positive"),
        (["--algo", "a2c", "--env", "gridworld:sparse", "--layouts", "2", "--seed", "1"], "give one of them"),
        (["--algo", "a2c", "--env", "gridworld:random:3", "--layouts", "2"], "handcrafted"),
    ],
)
def test_bad_arguments_are_one_line_usage_errors(capsys, argv, words):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert words in one_line_error(err)


def test_json_path_that_is_a_directory_is_refused(capsys, tmp_path):
    code, _, err = run(capsys, "--algo", "a2c", "--env", "gridworld:sparse", "--json", str(tmp_path))
    assert code == 2 and "is a directory" in one_line_error(err)
