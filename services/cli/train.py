"""`groove train`: meta-train an LPG update rule, tracked in MLflow, checkpointed with orbax.

    groove train [--preset P] [--config FILE] [-o key=value ...] [--address ADDR]
                 [--tracking-uri URI] [--experiment NAME] [--checkpoint-dir DIR]
                 [--checkpoint-every N] [--resume RUN_ID|DIR|latest] [--num-learners N]
                 [--max-steps N]

A bare ``groove train`` runs the ``cpu`` preset on an embedded local Ray, logging to the
sqlite store under the groove home (``$GROOVE_HOME``, default ``~/.groove``). The order
of work is the order of what can go wrong: the config is resolved and validated first
(exit 2), then the checkpoint to resume is found, Ray and MLflow are reached (exit 1
when they cannot be), and only then does JAX start.

On start it prints the MLflow run id and the checkpoint directory. Ctrl-C (or SIGTERM,
as `ray job stop` sends) finishes the meta-step in flight, writes a checkpoint and exits 130; ``--resume RUN_ID`` (or the
directory) continues exactly from the last intact checkpoint, into the same MLflow run.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import os
import threading
import time
import warnings
from pathlib import Path

from services.cli.common import (MetaTrainProgress, install_stop_signals, register_run, run_directory, run_tags,
                                 show_warning, validated_steps)
from services.config import layers, schema
from services.config import typed as typed_config
from services.config.presets import DEFAULT_PRESET, PRESETS
from services.runtime import disk, paths
from services.runtime.cluster import connect_ray
from services.runtime.errors import RuntimeFailure, UsageError, logged_failure, one_line
from services.runtime.jax_cache import setup_jax_cache


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="meta-train an LPG update rule (Ray, MLflow, orbax checkpoints)",
        description="Meta-train an LPG update rule over a PLR curriculum of Grid-World levels.",
    )
    p.add_argument("--preset", choices=PRESETS, default=None, help="base configuration (default: cpu)")
    p.add_argument("--config", metavar="FILE", default=None, help="YAML file of config keys over the preset")
    p.add_argument(
        "-o", "--override", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
        help="set one config key (dotted, value as YAML), e.g. -o curriculum.replay_prob=0.3; repeatable",
    )
    p.add_argument("--address", default=None, help="Ray cluster to join (auto, HOST:PORT, ray://HOST:PORT); default: start a local one")
    p.add_argument("--ray-dashboard", action="store_true",
                   help="start the embedded Ray's dashboard on 127.0.0.1 and print its URL (to see the run's actors)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: sqlite store under the groove home)")
    p.add_argument("--experiment", default=None, help="MLflow experiment name (config key experiment)")
    p.add_argument("--checkpoint-dir", default=None, metavar="DIR", help="this run's checkpoint directory (default: <home>/checkpoints/<run id>)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N", help="meta-steps between checkpoints")
    p.add_argument("--resume", default=None, metavar="RUN_ID|DIR|latest",
                   help="continue a run from its last intact checkpoint (latest: the experiment's newest run)")
    p.add_argument("--num-learners", type=int, default=None, metavar="N", help="learners, each with num_lifetimes lifetimes")
    p.add_argument("--max-steps", type=int, default=None, metavar="N", help="total meta-steps of the run")
    p.add_argument("--run-name", default=None, metavar="NAME", help="the MLflow run's name (default: PRESET-DATE-TIME)")
    p.add_argument("--tag", metavar="KEY=VALUE", action="append", default=[], dest="tags",
                   help="an MLflow tag on the run, e.g. --tag arm=groove; repeatable")
    p.add_argument("--description", default=None, metavar="TEXT",
                   help="the run's description (the MLflow run page's note)")
    p.add_argument("--parent-run-id", default=None, metavar="ID",
                   help="make the run a child of this MLflow run (a campaign's parent run)")
    p.set_defaults(run=run)


# -- configuration ---------------------------------------------------------------------


def _flags(args) -> dict:
    return {
        "num_learners": args.num_learners,
        "max_steps": args.max_steps,
        "checkpoint_every": args.checkpoint_every,
        "experiment": args.experiment,
    }


class _Plan:
    """What `run` resolved before touching Ray or MLflow."""

    def __init__(self, job, preset, resume_dir=None, resume_meta=None):
        self.job = job
        self.preset = preset
        self.resume_dir = resume_dir
        self.resume_meta = resume_meta
        self.tags: dict[str, str] = {}  # from the command line (`run_tags`)


def _plan(args) -> _Plan:
    if args.resume is None:
        data = layers.job_data(args.preset, args.config, args.overrides, _flags(args))
        schema.check(data)  # unknown keys and mistyped values, refused before JAX is imported
        from services.config import job as config

        job = config.from_dict(data)
        if args.checkpoint_dir is not None:
            _check_fresh_dir(Path(args.checkpoint_dir))
        return _Plan(job, args.preset or DEFAULT_PRESET)

    from services import checkpoints
    from services.config import job as config

    if args.preset is not None or args.config is not None:
        raise UsageError("--resume continues a run with its own config; drop --preset/--config (use -o for run length)")
    if args.checkpoint_dir is not None:
        raise UsageError("--resume takes the checkpoint directory itself; drop --checkpoint-dir")
    directory = _resume_dir(args)
    meta = checkpoints.Checkpointer(directory).latest_meta()
    saved = config.from_dict(meta["config"])
    data = typed_config.merge(meta["config"], {})
    for o in args.overrides:
        typed_config.apply_override(data, o)
    for key, value in _flags(args).items():
        if value is not None:
            data[key] = value
    job = config.from_dict(data)
    config.check_resume(saved, job)
    return _Plan(job, meta.get("preset", "?"), directory, meta)


def _check_fresh_dir(directory: Path) -> None:
    if directory.exists() and not directory.is_dir():
        raise UsageError(f"--checkpoint-dir {directory}: not a directory")
    if directory.is_dir() and any(p.name.isdigit() for p in directory.iterdir()):
        raise UsageError(f"--checkpoint-dir {directory} already holds checkpoints; continue them with --resume {directory}")


def _resume_dir(args) -> Path:
    if args.resume == "latest":
        return _latest_run_dir(args)
    return run_directory(args.resume, args.tracking_uri, "--resume")


def _latest_run_dir(args) -> Path:
    """``--resume latest``: the newest run (by start time) of the job's experiment (the
    ``experiment`` key, from the flags and overrides over the default preset) whose
    checkpoint directory holds a checkpoint. What a resubmitted job whose driver died
    runs, without knowing the run id."""
    from services import tracking
    from services.config import job as config

    experiment = config.resolve(None, None, args.overrides, _flags(args)).experiment
    uri = args.tracking_uri or paths.default_tracking_uri()
    client = tracking.connect(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise RuntimeFailure(f"--resume latest: no experiment {experiment!r} in {uri} (name it with --experiment)")
    runs = client.search_runs([exp.experiment_id], order_by=["attributes.start_time DESC"], max_results=100)
    for r in runs:
        tag = r.data.tags.get("groove.checkpoint_dir")
        if tag and Path(tag).is_dir() and any(p.name.isdigit() for p in Path(tag).iterdir()):
            return Path(tag)
    raise RuntimeFailure(f"--resume latest: no run of experiment {experiment!r} in {uri} has a checkpoint")


# -- the run ------------------------------------------------------------------------------


def _say(msg: str) -> None:
    print(msg, flush=True)


def run(args) -> int:
    # The driver's JAX must not reserve most of a GPU that a learner on the same node
    # will want (set before anything initialises a JAX backend).
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    plan = _plan(args)  # UsageError (2) or a missing checkpoint (1): nothing started yet
    plan.tags = run_tags(args.tags, args.run_name, args.description)
    if args.parent_run_id:
        plan.tags["mlflow.parentRunId"] = args.parent_run_id
    job = plan.job
    from services import tracking
    from services.config import job as config

    uri = args.tracking_uri or (plan.resume_meta or {}).get("tracking_uri") or paths.default_tracking_uri()
    if paths.sqlite_path(uri) is not None and uri == paths.default_tracking_uri():
        paths.groove_home().mkdir(parents=True, exist_ok=True)
    client = tracking.connect(uri)  # an unreachable store is refused before Ray starts

    import ray

    started_ray = connect_ray(args.address, dashboard=args.ray_dashboard)
    try:
        gpus = float(ray.cluster_resources().get("GPU", 0))
        use_gpu = config.check_cluster(job, gpus)
        return _train(args, plan, use_gpu, client, uri)
    finally:
        if started_ray:
            ray.shutdown()


def _train(args, plan: _Plan, use_gpu: bool, client, uri: str) -> int:
    from services import checkpoints, tracking
    from services.config import job as config
    from services.training.run import TrainingRun

    job = plan.job
    logged = None
    if plan.resume_meta is not None:
        run_id = plan.resume_meta["run_id"]
        logged = tracking.reopen_run(client, run_id)
        ckpt_dir = plan.resume_dir
        if plan.tags:
            from mlflow.entities import RunTag

            client.log_batch(run_id, tags=[RunTag(k, v) for k, v in plan.tags.items()])
    else:
        # A sqlite store would put artifacts in ./mlruns of whatever directory this runs
        # in (a job's temporary working dir): keep them next to the database instead.
        db = paths.sqlite_path(uri)
        artifact_location = (db.parent / "mlartifacts" / job.experiment).as_uri() if db is not None else None
        tags = {"groove.preset": plan.preset, "groove.format_version": str(checkpoints.FORMAT_VERSION),
                **tracking.source_tags(tracking.git_state()), **plan.tags}
        run_name = tags.pop("mlflow.runName", None) or f"{plan.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
        try:
            run_id = tracking.start_run(client, job.experiment, run_name, tags, config.flat_params(job), artifact_location)
        except RuntimeFailure:
            raise
        except Exception as e:
            raise RuntimeFailure(f"could not create the MLflow run in {uri}: {one_line(e, 240)}") from None
        ckpt_dir = Path(args.checkpoint_dir).expanduser().resolve() if args.checkpoint_dir else paths.run_checkpoint_dir(run_id)
        from mlflow.entities import RunTag

        client.log_batch(run_id, tags=[RunTag("groove.checkpoint_dir", str(ckpt_dir))])

    _say(f"groove train: MLflow run {run_id} (experiment {job.experiment!r}, {uri})")
    _say(f"groove train: checkpoints in {ckpt_dir}")

    ckpt_dir.mkdir(parents=True, exist_ok=True)
    tracker = tracking.Tracker(client, run_id, ckpt_dir, logged=logged)
    artifacts = ckpt_dir / "artifacts"

    status, code, final, reason = "FAILED", 1, None, None
    hook = None
    system = None
    if job.system_metrics_every_s:
        from services.tracking.system_metrics import SystemMetrics, next_step

        system = SystemMetrics(tracker, job.system_metrics_every_s, next_step(logged))
    stop = threading.Event()
    restore_sigint = install_stop_signals(
        stop, "groove train: interrupted; finishing this meta-step and writing a checkpoint (Ctrl-C again to abort)")
    try:
        # The first writes into the checkpoint directory: a full disk fails here already.
        tracker.spool.write_record(run_id, uri)
        artifacts.mkdir(exist_ok=True)
        (artifacts / "config.yaml").write_text(config.to_yaml(job))
        (artifacts / "checkpoints.txt").write_text(
            f"{ckpt_dir}\n\nresume with: groove train --resume {run_id} --tracking-uri {uri}\n"
        )
        for name in ("config.yaml", "checkpoints.txt"):
            tracker.log_artifact(artifacts / name)
        setup_jax_cache()
        meta = {
            "config": config.to_dict(job),
            "run_id": run_id,
            "tracking_uri": uri,
            "experiment": job.experiment,
            "preset": plan.preset,
            # the code that trained it, as η files exported from this checkpoint name it
            "commit": tracking.git_state().get("commit"),
        }
        training = TrainingRun.assemble(job, ckpt_dir, use_gpu=use_gpu, tracker=tracker, checkpoint_meta=meta,
                                        artifact_dir=artifacts)
        try:
            if training.uses_ray_learners:
                _say(f"groove train: {job.num_learners} Ray learners x {job.per_learner} lifetimes")
            _record_devices(client, run_id, training.learner_devices())
            registrar = None
            if job.registry_model:
                from services.tracking.registry import RunRegistrar

                validated = validated_steps(training.checkpointer.validation, job.metatest_levels, job.metatest_seeds)
                registrar = RunRegistrar(client, uri, run_id, job.registry_model, artifacts, artifacts / "config.yaml",
                                         validated=validated, flush=lambda: tracker.flush(timeout=10.0))
            hook = training.validation
            if hook is not None:
                hook.on_new_best = _best_registrar(registrar, job.lpg)
                _say(f"groove train: validation meta-test at step 0 and every {job.metatest_every} meta-steps")
            with warnings.catch_warnings():
                warnings.simplefilter("always", checkpoints.CheckpointWarning)
                warnings.showwarning = show_warning
                start = training.start(resume=plan.resume_meta is not None)
                if plan.resume_meta is not None:
                    _say(f"groove train: resumed at meta-step {start}{_faults_so_far(training.engine.fault_counts())}")
                bar = MetaTrainProgress(job.max_steps, start)
                try:
                    stopped = training.run(stop, on_step=bar.update)
                finally:
                    bar.close()
        finally:
            training.close()
        step = training.step
        if stopped:
            status, code = "KILLED", 130
            _say(f"groove train: stopped at meta-step {step}; checkpoint written. Continue with --resume {run_id}")
        else:
            status, code = "FINISHED", 0
            final = _final_line(step, run_id, uri, hook)
            if registrar is not None:
                _register_eta(registrar, ckpt_dir)
    except (UsageError, RuntimeFailure) as e:
        reason = str(e)
        raise
    except KeyboardInterrupt:
        status, code = "KILLED", 130
        raise
    except Exception as e:
        failure = (RuntimeFailure(disk.failure_line(ckpt_dir, f"groove train --resume {ckpt_dir}")) if disk.is_full(e)
                   else logged_failure("training", e, ckpt_dir / "error.log"))  # full: stop (docs/cluster.md)
        reason = str(failure)
        raise failure from None
    finally:
        restore_sigint()
        if system is not None:
            system.close()
        owed = _close_tracker(tracker, status, job.tracking_wait_s if status == "FINISHED" else 0.0, uri)
        # The line a failed run ended with, as a tag (kept after a resume: why it stopped).
        if reason is not None and (err := tracking.set_tag(client, run_id, "groove.failure", reason)):
            show_warning(f"could not tag the run with its failure: {err}", UserWarning, "", 0)
    if owed:
        raise RuntimeFailure(
            f"MLflow at {uri} still unreachable after {job.tracking_wait_s:g} s: {owed.describe()} {_owed_where(tracker, uri)}"
        )
    if final:
        _say(final)  # the last line: what came out, and what to do next
    return code


def _final_line(step: int, run_id: str, uri: str, hook) -> str:
    best = hook.best() if hook is not None else None
    if best is None:
        result = "no validation meta-test (metatest_every 0): the latest checkpoint counts as the best"
    else:
        at, agg = best
        low, high = agg["iqm_ci"]
        ci = f"95% CI {low:.3f}, {high:.3f}" if hook.request.seeds > 1 else "95% CI n/a (1 seed)"
        result = f"best validation IQM {agg['iqm']:.3f} [{ci}] at step {at}"
    store = "" if uri == paths.default_tracking_uri() else f" --tracking-uri {uri}"
    ui = "groove ui" if uri.startswith("sqlite:") or not store else f"open {uri}"
    if store and uri.startswith("sqlite:"):
        ui += store
    return (f"groove train: finished {step} meta-steps of run {run_id}; {result}. "
            f"Next: groove metatest --run-id {run_id} --suite gridworld{store}; {ui}")


def _faults_so_far(counts: dict) -> str:
    """What a resumed run's fault counters go on from (the checkpoint's), if it had any."""
    if not any(counts.values()):
        return ""
    return " (faults so far: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts.items()) + ")"


def _record_devices(client, run_id: str, per_learner: list[list[str]]) -> None:
    """Say which devices the learners see, and tag the run with it (and the JAX version)."""
    import jax
    from mlflow.entities import RunTag

    from services.runtime.devices import summary

    line = summary(per_learner)
    _say(f"groove train: learners see {line}")
    tags = {"groove.learner_devices": line, "groove.jax_version": jax.__version__,
            "groove.learner_platforms": ",".join(sorted({n.split(":")[0] for names in per_learner for n in names}))}
    try:
        client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])
    except Exception as e:  # the store went away since the run was created: the line above still says it
        show_warning(f"could not tag the run with its devices: {one_line(e, 200)}", UserWarning, "", 0)


def _register_eta(registrar, ckpt_dir: Path) -> None:
    """The run's best and last η as versions of its registered model (aliases best, last).
    A failure here costs the run nothing: its checkpoints hold both η, and the spool says
    `groove sync` still owes the registration."""
    from services.tracking.spool import Spool

    try:
        done = register_run(registrar, ckpt_dir)
    except Exception as e:  # the store, or the registry, refused: the checkpoints still hold η
        Spool(ckpt_dir).owe_registration(registrar.name)
        show_warning(f"η not registered as {registrar.name!r}: {one_line(e, 200)}; "
                      f"`groove sync {registrar.run_id}` registers it later", UserWarning, "", 0)
        return
    Spool(ckpt_dir).registered()
    _say("groove train: registered η as " + ", ".join(f"models:/{registrar.name}@{a} (version {v})" for a, v in done))


def _best_registrar(registrar, rule):
    """The validation hook's callback: a new best η is registered at once (alias best)."""
    if registrar is None:
        return None

    def on_new_best(step: int, eta) -> None:
        try:
            registrar.register("best", step, rule, eta)
        except Exception as e:  # the end of the run tries again
            show_warning(f"could not register the new best η (step {step}): {one_line(e, 200)}",
                          UserWarning, "", 0)

    return on_new_best


def _sync_command(run_id: str, uri: str) -> str:
    return f"groove sync {run_id}" + ("" if uri == paths.default_tracking_uri() else f" --tracking-uri {uri}")


def _close_tracker(tracker, status: str, wait_s: float, uri: str):
    """Close the run's tracking: a finished run waits up to ``wait_s`` for its store; an
    interrupted or failed one does not make its user wait (its spool is sent later)."""
    from services.tracking import TrackingWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrackingWarning)
        owed = tracker.close(status, wait_s=wait_s, on_wait=lambda msg: _say(f"groove train: {msg}"))
    if owed and status != "FINISHED":
        show_warning(f"{owed.describe()} not yet in MLflow; {_owed_where(tracker, uri)}", TrackingWarning, "", 0)
    return owed if status == "FINISHED" else None


def _owed_where(tracker, uri: str) -> str:
    if tracker.spool.error is not None:  # its disk is full, most likely with the store's
        return f"lost: the spool in {tracker.spool.dir} could not be written ({tracker.spool.error})"
    return f"kept in {tracker.spool.dir}; send them with: {_sync_command(tracker.run_id, uri)}"
