"""Meta-testing as a service: one Ray task per (environment, seed group), cached A2C
normalisers, the result JSON, plots, and an MLflow run.

    requests = [SuiteRequest("minatar", envs, seeds=16, budget=...)]
    results = run_metatest(requests, rule, eta, RayExecutor(), BaselineCache())

A task trains fresh agents on one environment for a group of seeds (``seeds_per_task``,
default 1: one task per (environment, seed), as many tasks as a cluster can spread);
the seeds of a group are vmapped inside one jit. Keys depend only on (suite,
environment, seed), so the grouping never changes a result. Where the cluster has GPUs
every task asks for a fraction of one (`RayExecutor.gpu_fraction`) and JAX in the
worker is told to take only that fraction of the GPU's memory.

The A2C normalisers are tasks too, but only for the (environment, seed) pairs the
on-disk `BaselineCache` lacks; they run alongside the rule's tasks.

`submit_metatest` starts the same work without waiting (for the coordinator's periodic
meta-test during training): poll ``ready()``, then ``result()``.
"""

# The package's public API, as one namespace (`from services import metatest`).
from services.metatest.executors import (  # noqa: F401
    InProcessExecutor,
    PendingMetatest,
    RayExecutor,
    run_metatest,
    submit_metatest,
)
from services.metatest.plan import (  # noqa: F401
    AGGREGATE_KEYS,
    DEFAULT_GPU_FRACTION,
    PROFILE_TAUS,
    SuiteRequest,
    Task,
    plan,
    run_task,
    summarize_baseline,
)
from services.metatest.plots import write_plots  # noqa: F401
from services.metatest.results import (  # noqa: F401
    SCORE_KEYS,
    format_table,
    json_safe,
    score_matrix,
    suite_result,
    write_json,
)
from services.metatest.sources import (  # noqa: F401
    METHOD_NAMES,
    Source,
    load_checkpoint,
    load_eta_file,
)
from services.metatest.tracking_rows import (  # noqa: F401
    log_results,
    mlflow_metrics,
    start_mlflow_run,
)
