"""η in the MLflow Model Registry: a run's learned rule as a versioned, aliased model.

At the end of a run its best validated η and its latest η are logged as MLflow models
(a `pyfunc` whose artifacts are the portable η file of `groove export-eta` and the run's
config) and registered under one name (``registry_model``, default ``groove-eta``) with
the aliases ``best`` and ``last`` (MLflow reserves ``latest``). The same version carries both when they are one
checkpoint.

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
import os
from pathlib import Path

ETA_ARTIFACT = "eta"
CONFIG_ARTIFACT = "config"
# The run's best validated η and its last one. MLflow reserves the alias "latest"
# (models:/NAME/latest already means the newest version), hence "last".
ALIASES = ("best", "last")

try:
    import mlflow.pyfunc as _pyfunc

    _PythonModel = _pyfunc.PythonModel
except ImportError:  # the GPU image of benchmarks/device_check.sh has no MLflow
    _PythonModel = object


import pydantic  # noqa: E402  (MLflow's own dependency)


class AgentRun(pydantic.BaseModel):
    """One row of the model's input: train a fresh agent on ``env`` for ``updates``."""

    env: str
    updates: int
    seed: int = 0


class EtaModel(_PythonModel):
    """A learned update rule that trains fresh agents (the pyfunc flavour of η)."""

    def load_context(self, context):
        from groove_core.portable import load_eta

        self.rule, self.eta = load_eta(context.artifacts[ETA_ARTIFACT])

    # The type hints are the model's signature: MLflow validates the input against them
    # (a DataFrame with the columns env, updates and optionally seed arrives as rows).
    def predict(self, context, model_input: list[AgentRun], params=None) -> list[float]:
        from groove_core.evaluation import suites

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
    from groove_core.evaluation import suites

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


def register(client, uri: str, run_id: str, name: str, files: dict[str, tuple[Path, Path]]) -> dict[str, str]:
    """Log each of ``files`` (alias → (η file, config file), aliases sharing one η file
    share a version) as an MLflow model of the run, register it under ``name`` and set
    the aliases; returns alias → version."""
    import mlflow

    with fluent_uri(uri):
        return _register(client, run_id, name, files, mlflow)


def _register(client, run_id: str, name: str, files, mlflow) -> dict[str, str]:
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
                info = mlflow.pyfunc.log_model(
                    name=f"eta-{alias}", python_model=str(Path(__file__).with_name("eta_model.py")),
                    artifacts={ETA_ARTIFACT: str(eta_file), CONFIG_ARTIFACT: str(config_file)},
                    pip_requirements=[], input_example=None,
                )
            mv = client.create_model_version(name, source=info.model_uri, run_id=run_id, model_id=info.model_id,
                                             tags={"groove.alias_at_creation": alias})
            versions[eta_file] = mv.version
        client.set_registered_model_alias(name, alias, versions[eta_file])
        out[alias] = versions[eta_file]
    return out


class RunRegistrar:
    """One run's registrations: ``register(alias, step, rule, eta)`` exports the η of
    ``step`` once, logs it as a model version once, and points ``alias`` at that version.
    The validation hook calls it for ``best`` whenever the best changes; the end of the run
    for ``best`` and ``last``."""

    def __init__(self, client, uri: str, run_id: str, name: str, directory: Path, config_file: Path):
        self.client, self.uri, self.run_id, self.name = client, uri, run_id, name
        self.directory, self.config_file = Path(directory), Path(config_file)
        self.versions: dict[int, str] = {}  # meta-step -> model version

    def register(self, alias: str, step: int, rule, eta, info: dict | None = None) -> str:
        from groove_core.portable import export_eta

        if step not in self.versions:
            path = export_eta(self.directory / f"eta_step{step:06d}.groove", rule, eta,
                              {"run_id": self.run_id, "step": int(step), "tracking_uri": self.uri, **(info or {})})
            self.versions[step] = register(self.client, self.uri, self.run_id, self.name,
                                           {alias: (path, self.config_file)})[alias]
        else:
            self.client.set_registered_model_alias(self.name, alias, self.versions[step])
        return self.versions[step]


@contextlib.contextmanager
def fluent_uri(uri: str):
    """MLflow's fluent API (log_model, download_artifacts) pointed at ``uri`` for a block,
    then put back: `mlflow.set_tracking_uri` also sets ``$MLFLOW_TRACKING_URI``, which would
    otherwise become this process's default store."""
    import mlflow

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
    import mlflow

    with fluent_uri(tracking_uri):
        local = Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=str(directory)))
    found = [p for p in local.rglob("*.groove")]
    if not found:
        raise ValueError(f"{model_uri} holds no groove η file (not a groove model)")
    return found[0]
