"""Meta-testing as a service: the result JSON and its arithmetic, the on-disk A2C cache,
Ray tasks against the in-process run, the Atari and MinAtar suites at tiny budgets, and
`groove metatest` / `groove export-eta` end to end from a real orbax checkpoint, logged
as an MLflow child run of its training run; the CLI's one-line errors (exit 2).

Budgets are tiny (2 updates, 2 envs) and shapes shared between tests, so JAX compiles
each function once for the module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import time

import jax
import numpy as np
import pytest

from groove_core.evaluation import suites
from groove_core.evaluation.suites import Budget
from groove_core.lpg.rule import LPGRule
from groove_core.metatrain import trainer_for
from groove_core.portable import export_eta, untrained_eta
from services.config import job as config
from services import checkpoints, metatest, tracking
from services.runtime import paths
from services.metatest.baseline_cache import BaselineCache
from services.cli import main
from services.metatest import InProcessExecutor, SuiteRequest

from cli_checks import one_line_error, set_groove_home
from store_template import fresh_store

RULE = LPGRule(hidden=4)
TINY = Budget(updates=2, num_envs=2, rollout_len=5, eval_episodes=2)
# At this budget A2C beats random on the two held-out levels but not on dense (dropped);
# chosen for it when the level space and A2C changed (walls over the padded grid, per-network clips).
GW = SuiteRequest("gridworld", ("heldout_014", "heldout_018", "dense"), seeds=2, budget=TINY, baseline_seeds=2)
TOP_KEYS = {"suite", "checkpoint", "envs", "aggregate"}
AGG_KEYS = {"iqm", "iqm_ci", "mean", "mean_ci", "median", "optimality_gap", "optimality_gap_ci"}
CLI_TINY = ["--seeds", "2", "--updates", "2", "--num-envs", "2", "--eval-episodes", "2", "--baseline-seeds", "1"]


@pytest.fixture(scope="module", autouse=True)
def home(tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    restore = set_groove_home(home)
    yield home
    restore()


@pytest.fixture(scope="module")
def eta():
    return untrained_eta(RULE, 1)


@pytest.fixture(scope="module")
def gridworld(eta, home):
    cache = BaselineCache(home / "cache-a")
    return cache, metatest.run_metatest([GW], RULE, eta, InProcessExecutor(), cache, reps=200)["gridworld"]


def cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


# -- the result --------------------------------------------------------------------------


def test_result_schema(gridworld):
    _, r = gridworld
    assert TOP_KEYS <= set(r) and r["suite"] == "gridworld"
    assert set(r["aggregate"]) == AGG_KEYS
    assert list(r["envs"]) == ["heldout_014", "heldout_018", "dense"]
    for name, e in r["envs"].items():
        assert len(e["returns"]) == len(e["normalized"]) == 2 and len(e["curve"]) == 2
        if e["a2c_return"] > e["random_return"]:
            want = (np.array(e["returns"]) - e["random_return"]) / (e["a2c_return"] - e["random_return"])
            np.testing.assert_allclose(e["normalized"], want, rtol=1e-9)
        else:  # at this budget A2C may not beat random: reported, left out
            assert e["normalized"] == [None, None] and name in r["dropped_envs"]
    assert r["num_tasks"] == 3 - len(r["dropped_envs"]) and r["num_tasks"] > 0
    assert set(r["fraction_below_75"]) >= {"fraction", "count", "of"}
    json.dumps(r, allow_nan=False)  # strict JSON: no NaN anywhere


def _outcome(returns, random_returns):
    returns = np.asarray(returns, np.float64)
    return suites.EnvOutcome(returns, np.asarray(random_returns, np.float64), np.full((returns.size, 2), 1.0), 10, 400)


def test_suite_result_arithmetic_by_hand():
    req = SuiteRequest("gridworld", ("a", "b", "c"), seeds=2, budget=TINY, baseline_seeds=2)
    outcomes = {"a": _outcome([1.0, 3.0], [0, 0]), "b": _outcome([0.5, 0.5], [0, 0]), "c": _outcome([9.0, 9.0], [0, 0])}
    baselines = {"a": suites.Baseline(2.0, 0.0), "b": suites.Baseline(1.5, 0.5), "c": suites.Baseline(0.1, 0.1)}
    r = metatest.suite_result(req, outcomes, baselines, method="m", reps=200)
    assert r["envs"]["a"]["normalized"] == [0.5, 1.5]  # (R - 0) / (2 - 0)
    assert r["envs"]["b"]["normalized"] == [0.0, 0.0]  # (0.5 - 0.5) / (1.5 - 0.5)
    assert r["envs"]["c"]["normalized"] == [None, None] and r["dropped_envs"] == ["c"]  # A2C = random
    agg = r["aggregate"]
    assert agg["mean"] == pytest.approx(0.5)  # mean of 0.5, 1.5, 0, 0
    assert agg["median"] == pytest.approx(0.5)  # median of the task means 1.0 and 0.0
    assert agg["optimality_gap"] == pytest.approx((0.5 + 0 + 1 + 1) / 4)
    assert agg["iqm"] == pytest.approx(0.25)  # middle half of [0, 0, 0.5, 1.5]
    for k in ("iqm", "mean", "optimality_gap"):
        lo, hi = agg[k + "_ci"]
        assert lo <= agg[k] <= hi
    # a: mean 1.0, b: mean 0.0 (< 0.75); c is not counted
    assert (r["fraction_below_75"]["count"], r["fraction_below_75"]["of"]) == (1, 2)
    assert r["num_tasks"] == 2
    json.dumps(r, allow_nan=False)


def test_baselines_are_cached_and_reused(gridworld, eta):
    cache, first = gridworld
    again = metatest.plan([GW], RULE, cache)
    assert again.baseline_tasks == [] and len(again.rule_tasks) == 6  # one task per (env, seed)
    more = metatest.plan([dataclasses.replace(GW, baseline_seeds=3)], RULE, cache)
    assert [t.seeds for t in more.baseline_tasks] == [(2,)] * 3  # only the new seed is trained
    second = metatest.run_metatest([GW], RULE, eta, InProcessExecutor(), cache, reps=200)["gridworld"]
    assert second["envs"] == first["envs"]


def test_grouped_seeds_give_the_same_result(gridworld, eta, home):
    _, first = gridworld
    cache = BaselineCache(home / "cache-b")
    grouped = metatest.run_metatest([GW], RULE, eta, InProcessExecutor(), cache, seeds_per_task=2, reps=200)
    for name, e in first["envs"].items():
        np.testing.assert_allclose(grouped["gridworld"]["envs"][name]["returns"], e["returns"], rtol=1e-5, atol=1e-6)


def test_minatar_suite_end_to_end(eta, home):
    req = SuiteRequest("minatar", ("breakout",), seeds=2, budget=TINY, baseline_seeds=1)
    r = metatest.run_metatest([req], RULE, eta, InProcessExecutor(), BaselineCache(home / "c"), reps=100)["minatar"]
    e = r["envs"]["breakout"]
    assert r["normalizer"] == "a2c" and len(e["returns"]) == 2
    if e["a2c_return"] > e["random_return"]:
        want = (np.array(e["returns"]) - e["random_return"]) / (e["a2c_return"] - e["random_return"])
        np.testing.assert_allclose(e["normalized"], want)
    else:  # not normalisable at this budget: reported, left out
        assert r["dropped_envs"] == ["breakout"] and e["normalized"] == [None, None]


def test_atari_suite_end_to_end(eta, home):
    from groove_core.envs.atari_scores import human_normalized

    req = SuiteRequest("atari", ("breakout",), seeds=1, budget=TINY, baseline_seeds=0,
                       env_options=(("max_episode_frames", 20),))  # 5-step episodes, so some finish
    plan = metatest.plan([req], RULE, BaselineCache(home / "c"))
    assert plan.baseline_tasks == []  # human-normalised: no A2C
    r = metatest.run_metatest([req], RULE, eta, InProcessExecutor(), BaselineCache(home / "c"), reps=100)["atari"]
    e = r["envs"]["breakout"]
    assert np.isfinite(e["returns"]).all()
    np.testing.assert_allclose(e["normalized"], human_normalized("breakout", np.array(e["returns"])))
    assert r["normalizer"] == "human" and "fraction_below_75" not in r


def test_table_and_plots(gridworld, tmp_path):
    from PIL import Image

    _, r = gridworld
    table = metatest.format_table(r)
    assert "heldout_018" in table and "iqm" in table and "levels under 75% of A2C" in table
    assert ("n/a (1 seed)" in table) == (r["seeds"] < 2)
    one = metatest.format_table({**r, "seeds": 1})  # one seed: no interval that reads as certainty
    assert "iqm" in one and "95% CI [" not in one and "95% CI n/a (1 seed)" in one
    files = metatest.write_plots(r, tmp_path)
    assert [f.name for f in files] == [f"gridworld_{n}.{x}" for n in ("curves", "scores", "profile") for x in ("png", "svg")]

    with Image.open(files[0]) as im:  # fit for a paper: 150 dpi PNG beside the SVG
        assert round(im.info["dpi"][0]) == 150
    assert files[1].read_text().lstrip().startswith("<?xml")
    for f in files[::2]:
        assert Image.open(f).size[0] > 100


def test_layout_names_are_valid_mlflow_metric_keys(gridworld, tmp_path):
    """A handcrafted layout (``dense@2``) logs to a real store (MLflow refuses ``@``)."""
    from services.metatest.tracking_rows import metric_name

    assert metric_name("dense@2") == "dense_layout2" and metric_name("heldout_001") == "heldout_001"
    _, r = gridworld
    renamed = {**r, "envs": {("dense@2" if k == "heldout_018" else k): v for k, v in r["envs"].items()}}
    uri = fresh_store(tmp_path / "m.db")
    client = tracking.connect(uri)
    run_id = tracking.start_run(client, "layouts", "t", {}, {}, (tmp_path / "art").as_uri())
    metatest.log_results(client, run_id, {"gridworld": renamed}, [])
    assert "gridworld/score/dense_layout2" in client.get_run(run_id).data.metrics


def test_mlflow_rows(gridworld):
    _, r = gridworld
    rows = metatest.mlflow_metrics({"gridworld": r})
    keys = {k for k, _, _ in rows}
    assert {"gridworld/iqm", "gridworld/iqm_ci_low", "gridworld/optimality_gap", "gridworld/score/heldout_018"} <= keys
    assert "gridworld/score/dense" not in keys  # not normalisable: no value to log
    assert all(np.isfinite(v) for _, v, _ in rows)
    curve_steps = sorted(s for k, _, s in rows if k == "gridworld/curve/dense")
    assert set(curve_steps) <= {1, 2}


# -- Ray ------------------------------------------------------------------------------------


def test_ray_tasks_match_the_in_process_run(ray_cluster, gridworld, eta):
    cache, first = gridworld
    executor = metatest.RayExecutor()
    assert executor.gpu_fraction == 0.0  # no GPU here: CPU tasks
    done = []
    r = metatest.run_metatest([GW], RULE, eta, executor, cache, on_done=done.append, reps=200)["gridworld"]
    assert len(done) == 6  # the baselines were cached: only the rule's (env, seed) tasks ran
    for name, e in first["envs"].items():
        np.testing.assert_allclose(r["envs"][name]["returns"], e["returns"], rtol=1e-5, atol=1e-6)
    pending = metatest.submit_metatest([GW], RULE, eta, executor, cache, reps=200)
    deadline = time.monotonic() + 300
    while not pending.ready() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert pending.result()["gridworld"]["envs"] == r["envs"]


# -- the CLI ----------------------------------------------------------------------------------


# Enough agent updates and evaluation episodes that A2C beats the random policy on heldout_001
# (with CLI_TINY's 2 updates it may not, and an unnormalisable level has no aggregate to log).
ENOUGH = ["--seeds", "2", "--updates", "30", "--num-envs", "8", "--eval-episodes", "16", "--baseline-seeds", "1"]


@pytest.fixture(scope="module")
def training_run(home, tmp_path_factory):
    """A real checkpoint of the smoke preset (η perturbed, as if trained) whose meta names
    an MLflow run in the home's sqlite store; and the η it started from."""
    job = config.resolve("smoke")
    state = trainer_for(job.core()).init()
    uri = paths.default_tracking_uri()
    client = tracking.connect(uri)
    run_id = tracking.start_run(client, job.experiment, "train", {}, {}, (home / "art").as_uri())
    trained = state.replace(eta=jax.tree.map(lambda x: x * 1.5 + 0.02, state.eta), step=state.step + 7)
    directory = tmp_path_factory.mktemp("ckpt") / "run"
    ckpt = checkpoints.Checkpointer(directory)
    ckpt.save(trained, {"config": config.to_dict(job), "run_id": run_id, "tracking_uri": uri,
                        "experiment": job.experiment, "preset": "smoke"})
    ckpt.close()
    return directory, run_id, client, job, state.eta, trained.eta


def test_an_eta_file_from_another_machine_logs_to_the_default_store(training_run, tmp_path):
    # An η file exported before η files named no path names the store it was trained with; on
    # another machine that store is absent, and the result goes, quietly, to this machine's
    # default store instead of failing.
    _, _, client, job, _, trained = training_run
    elsewhere = "sqlite:////nonexistent-groove-host/mlflow.db"
    eta_file = export_eta(tmp_path / "eta.groove", job.lpg, trained,
                          source={"method": "groove", "run_id": "0" * 32, "tracking_uri": elsewhere, "step": 7})
    code, stdout, err = cli("metatest", "--eta", str(eta_file), "--suite", "gridworld", "--envs", "heldout_001",
                            *ENOUGH, "--in-process")
    assert code == 0, err
    assert elsewhere not in stdout + err and "not on this machine" not in stdout
    run_id = stdout.split("MLflow run ")[1].split()[0]
    run = client.get_run(run_id)  # in the default store, a run of its own (its parent is not here)
    assert run.info.status == "FINISHED" and "mlflow.parentRunId" not in run.data.tags
    code, stdout, err = cli("metatest", "--eta", str(eta_file), "--suite", "gridworld", "--envs", "heldout_001",
                            *ENOUGH, "--in-process", "--no-mlflow")
    assert code == 0, err
    assert "MLflow store" not in stdout and "MLflow run" not in stdout  # nothing is logged, and nothing said of it


def test_untrained_is_the_eta_training_started_from(training_run):
    directory, _, _, job, initial, trained = training_run
    src = metatest.load_checkpoint(directory)
    assert src.step == 7 and src.method == "groove" and src.rule == job.lpg
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(src.eta), jax.tree.leaves(trained)))
    fresh = src.untrained()
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(fresh.eta), jax.tree.leaves(initial)))


def test_cli_end_to_end_child_run_export_and_eta_file(training_run, tmp_path):
    directory, parent, client, *_ = training_run
    out = tmp_path / "gw.json"
    enough = ENOUGH
    code, stdout, err = cli("metatest", "--checkpoint", str(directory), "--suite", "gridworld", "--envs", "heldout_001",
                            *enough, "--in-process", "--json", str(out))
    assert code == 0, err
    assert "gridworld — groove" in stdout and "iqm" in stdout
    result = json.loads(out.read_text())
    assert TOP_KEYS <= set(result) and result["checkpoint"] == str(directory.resolve())
    assert result["source"]["step"] == 7
    child = stdout.split("MLflow run ")[1].split()[0]
    run = client.get_run(child)
    assert run.data.tags["mlflow.parentRunId"] == parent and run.info.status == "FINISHED"
    assert "gridworld/iqm" in run.data.metrics
    arts = {a.path for a in client.list_artifacts(child, "metatest")}
    assert {"metatest/metatest.json", "metatest/gridworld_scores.png", "metatest/gridworld_curves.png"} <= arts

    eta_file = tmp_path / "eta.groove"
    code, stdout, err = cli("export-eta", "--checkpoint", str(directory), "--out", str(eta_file))
    assert code == 0, err
    from groove_core.portable import read_eta_file

    provenance = read_eta_file(eta_file)[0]["source"]  # the run, its experiment and step; no path of this machine
    assert provenance["run_id"] == parent and provenance["step"] == 7 and "experiment" in provenance
    assert not any(str(v).startswith(("/", "sqlite:")) for v in provenance.values()), provenance
    out2 = tmp_path / "gw2.json"
    code, _, err = cli("metatest", "--eta", str(eta_file), "--suite", "gridworld", "--envs", "heldout_001",
                       *enough, "--in-process", "--no-mlflow", "--json", str(out2))
    assert code == 0, err
    again = json.loads(out2.read_text())
    assert again["envs"]["heldout_001"]["returns"] == result["envs"]["heldout_001"]["returns"]
    assert again["method"] == "groove"

    code, _, err = cli("metatest", "--checkpoint", str(directory), "--untrained", "--suite", "gridworld",
                       "--envs", "heldout_001", *enough, "--in-process", "--no-mlflow", "--json", str(out2))
    assert code == 0, err
    base = json.loads(out2.read_text())
    assert base["method"] == "untrained" and base["envs"]["heldout_001"]["returns"] != result["envs"]["heldout_001"]["returns"]

    # `groove compare` reads a metatest run's result from MLflow by its run id.
    code, stdout, err = cli("compare", child, str(out2), "--out", str(tmp_path / "cmp.png"))
    assert code == 0, err
    assert "groove beats untrained on" in stdout and (tmp_path / "cmp.png").exists()


@pytest.mark.parametrize("argv, message", [
    (["--checkpoint", "/nonexistent/ckpt", "--suite", "gridworld"], "no such directory"),
    (["--eta", "/nonexistent/eta.groove", "--suite", "gridworld"], "no such file"),
    (["--untrained", "--suite", "minatar", "--envs", "pong"], "unknown minatar environment 'pong'"),
    (["--untrained", "--suite", "atari", "--envs", "Breakout"], "snake_case"),
    (["--untrained", "--suite", "gridworld", "--updates", "0"], "--updates must be positive"),
    (["--untrained", "--suite", "gridworld", "--updates", "-3"], "--updates must be positive"),
    (["--untrained", "--suite", "gridworld", "--seeds", "0"], "--seeds must be positive"),
    (["--untrained", "--suite", "all", "--envs", "breakout"], "one suite"),
    (["--untrained", "--suite", "gridworld", "--json", "/nonexistent/dir/x.json"], "does not exist"),
    (["--suite", "gridworld"], "name the η"),
    (["--untrained", "--suite", "procgen"], "invalid choice"),
    (["--untrained", "--suite", "gridworld", "--checkpoint", "a", "--eta", "b"], "not allowed with"),
])
def test_cli_errors_are_one_line_exit_2(argv, message):
    code, out, err = cli("metatest", *argv)
    assert code == 2 and out == ""
    assert message in one_line_error(err)


def test_cli_checkpoint_dir_without_checkpoints_and_damaged_eta(tmp_path):
    code, _, err = cli("metatest", "--checkpoint", str(tmp_path), "--suite", "gridworld")
    assert code == 2 and "no checkpoint in" in one_line_error(err)
    bad = tmp_path / "bad.groove"
    bad.write_bytes(b"GROOVE-ETA 1\n{}\n")
    code, _, err = cli("metatest", "--eta", str(bad), "--suite", "gridworld")
    assert code == 2 and "--eta" in one_line_error(err)
    code, _, err = cli("export-eta", "--checkpoint", str(tmp_path / "nothing"), "--out", str(tmp_path / "e"))
    assert code == 2 and "no such directory" in one_line_error(err)
    code, _, err = cli("metatest", "--run-id", "0" * 32, "--suite", "gridworld", "--tracking-uri",
                       fresh_store(tmp_path / "m.db"))
    assert code == 2 and "no such run" in one_line_error(err)


def test_multi_learner_checkpoint_is_meta_tested_and_exported(tmp_path):
    """A checkpoint of 2 learners x 2 lifetimes holds all 4 rows; metatest and export-eta
    restore it with the run's own shape (`checkpoints.abstract_state(job)`)."""
    job = config.resolve("smoke", overrides=["lifetimes_per_learner=2"], flags={"num_learners": 2})
    state = trainer_for(job.global_core()).init()
    assert state.lifetimes.size == 4 and job.core().num_lifetimes == 2
    directory = tmp_path / "run"
    ckpt = checkpoints.Checkpointer(directory)
    ckpt.save(state, {"config": config.to_dict(job), "run_id": None, "preset": "smoke"})
    ckpt.close()
    src = metatest.load_checkpoint(directory)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(src.eta), jax.tree.leaves(state.eta)))
    code, stdout, err = cli("metatest", "--checkpoint", str(directory), "--suite", "gridworld", "--envs", "heldout_001",
                            *CLI_TINY, "--in-process", "--no-mlflow", "--json", str(tmp_path / "gw.json"))
    assert code == 0, err
    assert json.loads((tmp_path / "gw.json").read_text())["checkpoint"] == str(directory.resolve())
    code, _, err = cli("export-eta", "--checkpoint", str(directory), "--out", str(tmp_path / "eta.groove"))
    assert code == 0, err and (tmp_path / "eta.groove").stat().st_size > 0


def test_checkpoint_of_another_format_is_one_line(tmp_path, monkeypatch):
    job = config.resolve("smoke")
    directory = tmp_path / "old"
    monkeypatch.setattr(checkpoints, "FORMAT_VERSION", 1)  # as the groove before the phases wrote it
    ckpt = checkpoints.Checkpointer(directory)
    ckpt.save(trainer_for(job.global_core()).init(), {"config": config.to_dict(job), "run_id": None})
    ckpt.close()
    monkeypatch.undo()
    code, _, err = cli("export-eta", "--checkpoint", str(directory), "--out", str(tmp_path / "e"))
    assert code != 0
    assert "another version of groove" in one_line_error(err) and "format version 1" in one_line_error(err)


def test_which_checkpoint_best_latest_or_a_step(tmp_path):
    """`--which best` (the default) takes the best validated step, `latest` the newest,
    a number that step; retention keeps the best beside the latest few."""
    job = config.resolve("smoke")
    state = trainer_for(job.global_core()).init()
    directory = tmp_path / "run"
    ckpt = checkpoints.Checkpointer(directory, max_to_keep=1)
    meta = {"config": config.to_dict(job), "run_id": None}
    etas = {}
    for step in (0, 3, 6):
        etas[step] = jax.tree.map(lambda x, s=step: x + s, state.eta)
        ckpt.save(state.replace(eta=etas[step], step=state.step + step), meta)
        ckpt.wait()
        ckpt.validation.expect(step)
        ckpt.validation.record(step, {0: 0.2, 3: 0.9, 6: 0.5}[step])
    ckpt.apply_retention()
    assert ckpt.steps() == [3, 6]  # the latest (6) and the best (3); 0 went
    ckpt.close()
    for which, step in (("best", 3), ("latest", 6), (6, 6)):
        src = metatest.load_checkpoint(directory, which)
        assert src.step == step and np.array_equal(jax.tree.leaves(src.eta)[0], jax.tree.leaves(etas[step])[0])
    code, _, err = cli("export-eta", "--checkpoint", str(directory), "--out", str(tmp_path / "e.groove"))
    assert code == 0 and "meta-step 3" in _ + err
    code, out, err = cli("export-eta", "--checkpoint", str(directory), "--which", "latest", "--out", str(tmp_path / "e"))
    assert code == 0 and "meta-step 6" in out
    code, _, err = cli("export-eta", "--checkpoint", str(directory), "--which", "4", "--out", str(tmp_path / "e"))
    assert code != 0 and "no checkpoint at step 4" in one_line_error(err)
    code, _, err = cli("export-eta", "--checkpoint", str(directory), "--which", "first", "--out", str(tmp_path / "e"))
    assert code == 2 and "--which 'first'" in one_line_error(err)
