"""η in the MLflow Model Registry: a run's learned rule as a versioned, aliased model.

A run's best validated η (as it becomes the best) and, at its end, its latest η are
logged as MLflow models (a `pyfunc` whose artifacts are the portable η file of `groove
export-eta` and the run's config) and registered under one name (``registry_model``,
default ``groove-eta``) with the aliases ``best`` and ``last`` (MLflow reserves
``latest``). The same version carries both when they are one checkpoint. Each model is
named for its meta-step (``eta-step000800``) and logged *at* that step, so the model's
page shows that step's validation metrics; its registered version carries a description
(the step, the validation IQM with its interval, the run) and the same figures as tags.

The pyfunc model trains an agent: its input is a table of ``env`` (a name `groove
metatest --envs` accepts: ``dense``, ``heldout_003``, ``breakout``, …) and ``updates``
(agent updates), with an optional ``seed``; its output is the trained agent's return
(the final policy's mean episodic return), one per row.

    import mlflow, pandas as pd
    model = mlflow.pyfunc.load_model("models:/groove-eta@best")
    model.predict(pd.DataFrame({"env": ["dense", "breakout"], "updates": [200, 100]}))

`groove metatest --model models:/groove-eta@best` and `groove export-eta --model …`
read η from such a model.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from pathlib import Path

import mlflow
import mlflow.pyfunc
import pydantic  # MLflow's own dependency
from mlflow.utils.mlflow_tags import MLFLOW_MODEL_VERSIONS

from groove_core.evaluation import suites
from groove_core.portable import export_eta, load_eta

ETA_ARTIFACT = "eta"
CONFIG_ARTIFACT = "config"
# The run's best validated η and its last one. MLflow reserves the alias "latest"
# (models:/NAME/latest already means the newest version), hence "last".
ALIASES = ("best", "last")


class AgentRun(pydantic.BaseModel):
    """One row of the model's input: train a fresh agent on ``env`` for ``updates``."""

    env: str
    updates: int
    seed: int = 0


class EtaModel(mlflow.pyfunc.PythonModel):
    """A learned update rule that trains fresh agents (the pyfunc flavour of η)."""

    def load_context(self, context):
        self.rule, self.eta = load_eta(context.artifacts[ETA_ARTIFACT])

    # The type hints are the model's signature: MLflow validates the input against them
    # (a DataFrame with the columns env, updates and optionally seed arrives as rows).
    def predict(self, context, model_input: list[AgentRun], params=None) -> list[float]:
        returns = []
        for row in model_input:
            row = AgentRun.model_validate(row) if not isinstance(row, AgentRun) else row
            suite, env = suite_of(row.env)
            budget = suites.Budget(updates=row.updates, num_envs=suites.get_suite(suite).num_envs)
            outcome = suites.train_env(suite, env, (row.seed,), suites.rule_for(suite, self.rule), self.eta, budget)
            returns.append(float(outcome.returns[0]))
        return returns



def suite_of(name: str) -> tuple[str, str]:
    """``(suite, env)`` of an environment name (``suite:env`` also accepted); ValueError
    naming the suites' choices otherwise."""
    if ":" in name and name.split(":", 1)[0] in suites.SUITES:
        suite, env = name.split(":", 1)
        suites.get_suite(suite).resolve_envs([env])
        return suite, env
    errors = []
    for suite in suites.SUITES:
        try:
            (env,) = suites.get_suite(suite).resolve_envs([name])
            return suite, env
        except ValueError as e:
            errors.append(str(e))
    raise ValueError(f"no suite has an environment {name!r} ({'; '.join(errors)})")


def describe(step: int, run_id: str, validation: dict | None) -> tuple[str, dict[str, str]]:
    """The registered version's description and tags for the η of ``step``; ``validation``:
    that step's ``{"iqm", "iqm_ci", "levels", "seeds"}`` (None: not validated). One agent
    seed gives no interval (resampling one seed gives it back), and the text says so."""
    tags = {"groove.step": str(step), "groove.run_id": run_id}
    if validation is None:
        return f"η at meta-step {step} of run {run_id}; not validated at that step.", tags
    iqm, ci = validation["iqm"], validation.get("iqm_ci")
    interval = f" [95% CI {ci[0]:.3f}, {ci[1]:.3f}]" if ci is not None and all(map(math.isfinite, ci)) else ""
    if validation.get("seeds") == 1:
        interval, ci = " [95% CI n/a (1 seed)]", None
    levels = f" over {validation['levels']} levels" if validation.get("levels") else ""
    tags["groove.validation_iqm"] = f"{iqm:.6g}"
    if ci is not None and interval:
        tags["groove.validation_iqm_ci"] = f"{ci[0]:.6g},{ci[1]:.6g}"
    return (f"η at meta-step {step} of run {run_id}: validation IQM {iqm:.3f}{interval}{levels} "
            "(A2C-normalised return on levels of the training distribution)."), tags


def register(client, uri: str, run_id: str, name: str, files: dict[str, tuple[Path, Path]], step: int,
             validation: dict | None = None) -> dict[str, str]:
    """Log each of ``files`` (alias → (η file, config file), aliases sharing one η file
    share a version), the η of meta-step ``step``, as an MLflow model of the run at that
    step, register it under ``name`` (described by `describe`) and set the aliases;
    returns alias → version."""
    with fluent_uri(uri):
        return _register(client, run_id, name, files, step, validation)


def _register(client, run_id: str, name: str, files, step: int, validation) -> dict[str, str]:
    try:
        client.get_registered_model(name)
    except Exception:
        client.create_registered_model(name, description="GROOVE/LPG learned update rules (η); "
                                       "the pyfunc trains an agent: input env + updates, output its return")
    versions: dict[Path, str] = {}
    out = {}
    for alias, (eta_file, config_file) in files.items():
        if eta_file not in versions:
            with mlflow.start_run(run_id=run_id):
                # At its step: MLflow links the run's metrics of that step (in the store by
                # now) to the model, which is what its page shows.
                info = mlflow.pyfunc.log_model(
                    name=f"eta-step{step:06d}", python_model=str(Path(__file__).with_name("eta_model.py")),
                    artifacts={ETA_ARTIFACT: str(eta_file), CONFIG_ARTIFACT: str(config_file)},
                    pip_requirements=[], input_example=None, step=int(step),
                )
            description, tags = describe(step, run_id, validation)
            mv = client.create_model_version(name, source=info.model_uri, run_id=run_id, model_id=info.model_id,
                                             description=description,
                                             tags={**tags, "groove.alias_at_creation": alias})
            # What the logged model's page reads to say it is registered and link the version:
            # MLflow's own register_model sets it, create_model_version does not.
            client.set_logged_model_tags(info.model_id, {
                MLFLOW_MODEL_VERSIONS: json.dumps([{"name": name, "version": str(mv.version)}])})
            versions[eta_file] = mv.version
        client.set_registered_model_alias(name, alias, versions[eta_file])
        out[alias] = versions[eta_file]
    return out


class RunRegistrar:
    """One run's registrations: ``register(alias, step, rule, eta)`` exports the η of
    ``step`` once, logs it as a model version once, and points ``alias`` at that version.
    The validation hook calls it for ``best`` whenever the best changes; the end of the run
    for ``best`` and ``last``. ``validated(step)`` gives a step's validation figures
    (`describe`'s), or None; ``flush()`` puts the run's metrics logged so far in the store
    (so that the model logged at a step finds that step's metrics there)."""

    def __init__(self, client, uri: str, run_id: str, name: str, directory: Path, config_file: Path,
                 validated=None, flush=None):
        self.client, self.uri, self.run_id, self.name = client, uri, run_id, name
        self.directory, self.config_file = Path(directory), Path(config_file)
        self.validated = validated or (lambda step: None)
        self.flush = flush or (lambda: True)
        self.versions: dict[int, str] = {}  # meta-step -> model version

    def register(self, alias: str, step: int, rule, eta, info: dict | None = None) -> str:
        if step not in self.versions:
            path = export_eta(self.directory / f"eta_step{step:06d}.groove", rule, eta,
                              {"run_id": self.run_id, "step": int(step), **(info or {})})
            self.flush()
            self.versions[step] = register(self.client, self.uri, self.run_id, self.name,
                                           {alias: (path, self.config_file)}, step, self.validated(step))[alias]
        else:
            self.client.set_registered_model_alias(self.name, alias, self.versions[step])
        return self.versions[step]


@contextlib.contextmanager
def fluent_uri(uri: str):
    """MLflow's fluent API (log_model, download_artifacts) pointed at ``uri`` for a block,
    then put back: `mlflow.set_tracking_uri` also sets ``$MLFLOW_TRACKING_URI``, which would
    otherwise become this process's default store."""
    saved_env, saved = os.environ.get("MLFLOW_TRACKING_URI"), mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(uri)
    try:
        yield
    finally:
        mlflow.set_tracking_uri(saved)
        if saved_env is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = saved_env


def download_eta(model_uri: str, tracking_uri: str, directory: Path) -> Path:
    """The portable η file of a registered (or logged) groove model, downloaded."""
    with fluent_uri(tracking_uri):
        local = Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=str(directory)))
    found = [p for p in local.rglob("*.groove")]
    if not found:
        raise ValueError(f"{model_uri} holds no groove η file (not a groove model)")
    return found[0]
