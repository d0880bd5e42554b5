"""The code MLflow keeps with a registered η ("models from code"): loading the model runs
this file, which makes the groove pyfunc (`services.tracking.registry.EtaModel`). Nothing is
pickled, so loading a model executes only this, from an installed groove."""

from mlflow.models import set_model

from services.tracking.registry import EtaModel

set_model(EtaModel())
