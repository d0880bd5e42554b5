"""Meta-test suites: normalisation arithmetic against hand-computed values, environment
lists, held-out levels, seed keys, and the in-jit suites end to end at tiny budgets."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.envs.levels import parse_level
from groove_core.evaluation import heldout, suites
from groove_core.evaluation.suites import Baseline, Budget
from groove_core.lpg.network import init_lpg
from groove_core.lpg.rule import LPGRule

RULE = LPGRule(hidden=4)
TINY = Budget(updates=2, num_envs=2, rollout_len=5, eval_episodes=2)


@pytest.fixture(scope="module")
def eta():
    return init_lpg(jax.random.PRNGKey(3), RULE)


# -- arithmetic ---------------------------------------------------------------------------


def test_a2c_normalisation_by_hand():
    b = Baseline(a2c_return=2.0, random_return=-1.0)  # A2C is 3 above random
    got = suites.normalize("gridworld", "dense", np.array([2.0, -1.0, 0.5, 5.0]), b)
    np.testing.assert_allclose(got, [1.0, 0.0, 0.5, 2.0])
    got = suites.normalize("minatar", "breakout", np.array([3.0]), Baseline(a2c_return=10.0, random_return=1.0))
    np.testing.assert_allclose(got, [2.0 / 9.0])


def test_a2c_not_beating_random_is_not_normalisable():
    got = suites.normalize("gridworld", "sparse", np.array([0.3, 0.9]), Baseline(a2c_return=0.2, random_return=0.2))
    assert np.isnan(got).all()
    with pytest.raises(ValueError, match="baseline"):
        suites.normalize("minatar", "breakout", np.array([1.0]))


def test_human_normalisation_by_hand():
    # breakout: random 1.7, human 30.5 (the standard table)
    got = suites.normalize("atari", "breakout", np.array([1.7, 30.5, 16.1]))
    np.testing.assert_allclose(got, [0.0, 1.0, 0.5])
    # pong: random -20.7, human 14.6; a score of 0 is 20.7 / 35.3 of the way
    np.testing.assert_allclose(suites.normalize("atari", "pong", np.array([0.0])), [20.7 / 35.3])


def test_fraction_below_75_percent():
    scores = {"a": np.array([0.5, 0.9]), "b": np.array([1.0, 1.2]), "c": np.array([0.7, 0.79]),
              "d": np.array([np.nan, 1.0])}
    got = suites.fraction_below(scores)
    # means: a 0.70 < 0.75, b 1.1, c 0.745 < 0.75; d is not normalisable and not counted
    assert (got["count"], got["of"], got["envs"]) == (2, 3, ["a", "c"])
    assert got["fraction"] == pytest.approx(2 / 3)


def test_atari_score_is_the_last_tenth_of_episodes():
    assert suites.atari_score(np.arange(1.0, 21.0)) == pytest.approx(19.5)  # last 2 of 20
    assert suites.atari_score(np.array([4.0, 8.0])) == 8.0  # at least one
    assert suites.atari_score(np.arange(2000.0)) == pytest.approx(np.arange(1900.0, 2000.0).mean())  # at most 100
    assert np.isnan(suites.atari_score(np.zeros(0)))


def test_curve_points_average_chunks_ignoring_empty_updates():
    per_update = np.array([1.0, np.nan, 3.0, np.nan, np.nan, np.nan])
    np.testing.assert_allclose(suites.curve_points(per_update, 3), [1.0, 3.0, np.nan])


# -- environments and keys -------------------------------------------------------------------


def test_env_lists_and_groups():
    gw = suites.get_suite("gridworld")
    names = gw.env_names(3)
    # Each handcrafted level at 8 layout seeds by default.
    layouts = tuple(f"{n}@{i}" for n in ("dense", "sparse", "long", "longer", "long_dense") for i in range(8))
    assert names == ("heldout_000", "heldout_001", "heldout_002") + layouts
    assert gw.resolve_envs(["handcrafted", "heldout_001", "dense@3"], 3) == layouts + ("heldout_001",)
    assert gw.resolve_envs(["dense", "long@12"], 3) == ("dense", "long@12")  # any layout seed by name
    assert gw.resolve_envs(None, 3) == names
    for bad in ("dense@x", "nope@1"):
        with pytest.raises(ValueError):
            gw.resolve_envs([bad], 3)
    with pytest.raises(ValueError, match="heldout_003"):
        gw.resolve_envs(["heldout_003"], 3)
    assert suites.get_suite("minatar").env_names() == ("asterix", "breakout", "freeway", "space_invaders")
    assert len(suites.get_suite("atari").env_names()) == 57
    with pytest.raises(ValueError, match="snake_case"):
        suites.get_suite("atari").resolve_envs(["Breakout"])
    with pytest.raises(ValueError, match="unknown suite"):
        suites.get_suite("procgen")


def test_layouts_are_distinct_levels_and_their_spread_is_reported():
    a, b = suites.gridworld_level("long@0"), suites.gridworld_level("long@1")
    assert int(a.start) != int(b.start) or not np.array_equal(np.asarray(a.obj_cell), np.asarray(b.obj_cell))
    assert np.array_equal(np.asarray(suites.gridworld_level("long").obj_cell), np.asarray(a.obj_cell))
    spread = suites.layout_spread({"long@0": np.array([0.2, 0.4]), "long@1": np.array([1.0, 1.0]),
                                   "heldout_000": np.array([5.0, 5.0])})
    assert set(spread) == {"long"}
    assert spread["long"]["layouts"] == 2 and spread["long"]["mean"] == pytest.approx(0.65)
    assert (spread["long"]["min"], spread["long"]["max"]) == (pytest.approx(0.3), 1.0)


def test_heldout_levels_are_fixed_and_not_the_cli_random_stream():
    a = suites.gridworld_level("heldout_005")
    b = jax.tree.map(lambda x: x[5], heldout.heldout_levels(8, suites.HELDOUT_SEED, suites.HELDOUT_DIST))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    # `random:SEED` levels (and every PRNGKey(seed) stream) are other draws.
    for s in range(8):
        other = parse_level(f"random:{s}")
        assert not all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(other)))


def test_seed_keys_differ_by_every_part():
    k = lambda *a: tuple(np.asarray(jax.random.key_data(suites.seed_key(*a))).tolist())  # noqa: E731
    keys = {k("gridworld", "dense", 0), k("gridworld", "dense", 1), k("gridworld", "sparse", 0),
            k("minatar", "dense", 0), k("gridworld", "dense", 0, suites.ROLE_BASELINE)}
    assert len(keys) == 5
    assert k("gridworld", "dense", 0) == k("gridworld", "dense", 0)


def test_deep_agents_use_adam_5e4_and_the_same_network():
    r = suites.rule_for("minatar", RULE)
    assert (r.optimizer, r.policy_lr, r.y_lr) == ("adam", 5e-4, 5e-4)
    assert (r.hidden, r.cell, r.y_dim, r.embed_width) == (RULE.hidden, RULE.cell, RULE.y_dim, RULE.embed_width)
    assert suites.rule_for("gridworld", RULE) is RULE
    assert suites.baseline_rule("atari").opt.optimizer == "adam"


# -- end to end at tiny budgets ----------------------------------------------------------------


def test_gridworld_results_do_not_depend_on_seed_grouping(eta):
    both = suites.train_env("gridworld", "heldout_001", (0, 1), RULE, eta, TINY)
    one = suites.train_env("gridworld", "heldout_001", (1,), RULE, eta, TINY)
    assert both.returns.shape == (2,) and both.curves.shape == (2, 2) and both.updates == 2
    assert both.env_steps == 2 * 5 * 2
    np.testing.assert_allclose(both.returns[1], one.returns[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(both.random_returns[1], one.random_returns[0], rtol=1e-5, atol=1e-6)
    assert np.isfinite(both.returns).all()


def test_gridworld_default_budget_is_the_level_lifetime():
    assert suites.default_updates("gridworld", "dense") == 2500
    lifetime = int(suites.gridworld_level("heldout_002").lifetime)
    assert suites.default_updates("gridworld", "heldout_002") == lifetime
    assert suites.default_updates("minatar", "breakout") == 100_000


def test_eta_changes_the_gridworld_result(eta):
    """The learned rule is really driven by η: a different η trains differently."""
    a = suites.train_env("gridworld", "heldout_001", (0, 1), RULE, eta, TINY)
    other = jax.tree.map(lambda x: x * 3.0 + 0.5, eta)
    b = suites.train_env("gridworld", "heldout_001", (0, 1), RULE, other, TINY)
    assert not np.allclose(a.returns, b.returns)


@pytest.mark.slow  # 24 s here; `groove metatest`'s MinAtar suite end to end stays in the default suite
def test_minatar_end_to_end(eta):
    rule = suites.rule_for("minatar", RULE)
    out = suites.train_env("minatar", "breakout", (0, 1), rule, eta, TINY)
    assert out.returns.shape == (2,) and np.isfinite(out.returns).all() and (out.returns >= 0).all()
    assert np.isfinite(out.random_returns).all()
    base = suites.train_env("minatar", "breakout", (0,), suites.baseline_rule("minatar"), None, TINY,
                            role=suites.ROLE_BASELINE)
    assert np.isfinite(base.returns).all()


def test_budget_validation():
    with pytest.raises(ValueError, match="updates"):
        Budget(updates=0).validate()
    with pytest.raises(ValueError, match="num_envs"):
        dataclasses.replace(TINY, num_envs=0).validate()
    assert jnp.int32(suites.get_suite("atari").budget().num_envs) == 16
