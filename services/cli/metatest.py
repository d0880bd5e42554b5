"""`groove metatest`: train fresh agents with a learned η on unseen environments.

    groove metatest (--checkpoint DIR | --run-id ID | --eta FILE) [--untrained]
                    --suite gridworld|minatar|atari|all [--envs a,b] [--seeds N]
                    [--updates N] [--num-envs N] [--address ADDR] [--in-process]
                    [--tracking-uri URI] [--no-mlflow] [--json FILE]

    groove export-eta (--checkpoint DIR | --run-id ID) --out FILE

``--updates`` counts agent updates per agent, each from 20 interactions in every parallel
env (the paper's "train steps"); by default each Grid-World level trains for its own
lifetime and MinAtar and Atari agents for 100,000 updates. ``--untrained`` scores the
η the training run started from (drawn from its seed): the baseline a trained η must
beat. One Ray task per (environment, seed) runs on the cluster at ``--address`` (by
default a local one); the A2C normalisers are cached under the groove home.

Prints a table per suite; ``--json FILE`` writes the result (``--suite all``: an object
mapping each suite to its result); the plots go to ``<groove home>/metatest/<run>/`` and,
with the result, to an MLflow run: a child of the training run when the checkpoint
names one, else a run of its own in experiment ``groove-metatest``.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
import textwrap
import time
import warnings
from pathlib import Path

from services.cli.common import interrupt_on_stop_signals
from services.runtime import paths
from services.runtime.cluster import connect_ray
from services.runtime.errors import RuntimeFailure, UsageError, check_writable, logged_failure, one_line
from services.runtime.jax_cache import setup_jax_cache

SUITE_CHOICES = ("gridworld", "minatar", "atari", "all")
DEFAULT_SEEDS = {"gridworld": 5, "minatar": 16, "atari": 5}  # the paper: 16 agents per MinAtar game, 5 on Atari
EXPERIMENT = "groove-metatest"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "metatest",
        help="meta-test a learned rule on held-out Grid-Worlds, MinAtar and Atari",
        description="Train fresh agents with a learned η on unseen environments; normalised scores with "
        "IQM, mean, median and optimality gap (95% stratified-bootstrap CIs).",
    )
    _source_args(p, eta_file=True)
    p.add_argument("--untrained", action="store_true",
                   help="score the η the run started from (its seed's draw) instead of the trained one")
    p.add_argument("--suite", required=True, choices=SUITE_CHOICES)
    p.add_argument("--envs", default=None, metavar="A,B",
                   help="environments of the suite (gridworld: heldout_000…, dense, sparse, long, longer, "
                   "long_dense, heldout, handcrafted; minatar: breakout, …; atari: snake_case games). "
                   "Default: the whole suite; Atari: breakout, pong, space_invaders, ms_pacman, seaquest")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="agent seeds per environment (default: " + ", ".join(f"{k} {v}" for k, v in DEFAULT_SEEDS.items()) + ")")
    p.add_argument("--updates", type=int, default=None, metavar="N",
                   help="agent updates per agent, each from 20 steps in every parallel env "
                   "(default: level lifetimes; MinAtar and Atari 100000)")
    p.add_argument("--num-envs", type=int, default=None, metavar="N",
                   help="parallel envs per agent (default 64; Atari 16)")
    p.add_argument("--eval-episodes", type=int, default=64, metavar="N",
                   help="evaluation episodes behind each final return (default 64)")
    p.add_argument("--heldout", type=int, default=None, metavar="N",
                   help="held-out Grid-World levels in the suite (default 64)")
    p.add_argument("--baseline-seeds", type=int, default=None, metavar="N",
                   help="A2C seeds behind each normaliser (default 5)")
    p.add_argument("--seeds-per-task", type=int, default=1, metavar="K",
                   help="seeds vmapped together in one Ray task (default 1: a task per (env, seed))")
    p.add_argument("--gpu-fraction", type=float, default=None, metavar="F",
                   help="GPU share per task where the cluster has GPUs (default 0.25)")
    p.add_argument("--method", default=None, metavar="LABEL",
                   help="the method's name in the result (default: groove or lpg from the run's curriculum; "
                   "untrained); `groove compare` groups results by it")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join (auto, HOST:PORT, ray://HOST:PORT); default: start a local one")
    p.add_argument("--in-process", action="store_true", help="run every task in this process, without Ray")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: the training run's where "
                   "this machine has it, else the sqlite store under the groove home)")
    p.add_argument("--no-mlflow", action="store_true", help="do not log to MLflow")
    p.add_argument("--json", default=None, metavar="FILE", help="write the result to FILE")
    p.set_defaults(run=run)
    _show_source_required(p)


def _show_source_required(p) -> None:
    """argparse shows a group that is not required in brackets; the η source is required,
    unless ``--untrained`` alone asks for the default rule's fresh η: say so in the usage."""
    usage = " ".join(p.format_usage().removeprefix("usage: ").split())
    group = "[--checkpoint DIR | --run-id ID | --eta FILE | --model URI]"
    if group in usage:
        usage = usage.replace(group, "(--checkpoint DIR | --run-id ID | --eta FILE | --model URI | --untrained)")
        usage = usage.replace(" [--untrained]", "")
        p.usage = textwrap.fill(usage, width=88, subsequent_indent=" " * (len(p.prog) + 8), break_on_hyphens=False)


def add_export_parser(sub) -> None:
    p = sub.add_parser(
        "export-eta",
        help="write a checkpoint's η as one portable file (needs only groove_core to load)",
        description="Export η and the LPG rule's settings as one file; load it with "
        "groove_core.portable.load_eta(path).",
    )
    _source_args(p, eta_file=False)
    p.add_argument("--tracking-uri", default=None, help="MLflow store to look a run id up in")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    p.set_defaults(run=run_export)


def _source_args(p, eta_file: bool) -> None:
    g = p.add_mutually_exclusive_group(required=not eta_file)
    g.add_argument("--checkpoint", metavar="DIR", help="a training run's checkpoint directory")
    g.add_argument("--run-id", metavar="ID", help="a training run's MLflow run id")
    if eta_file:
        g.add_argument("--eta", metavar="FILE", help="a file written by `groove export-eta`")
    g.add_argument("--model", metavar="URI", help="a registered η: models:/NAME@ALIAS (e.g. models:/groove-eta@best) "
                   "or models:/NAME/VERSION")
    p.add_argument("--which", default="best", metavar="best|latest|STEP",
                   help="which checkpoint of the run: the best on its validation set (the default; the "
                        "latest when none was validated), the latest, or a meta-step")


# -- checks before any work ------------------------------------------------------------------


def _positive(name: str, value) -> None:
    if value is not None and value <= 0:
        raise UsageError(f"{name} must be positive, got {value}")


def _requests(args) -> list:
    from groove_core.evaluation import suites
    from services.metatest import SuiteRequest

    for name in ("--seeds", "--updates", "--num-envs", "--eval-episodes", "--heldout", "--seeds-per-task",
                 "--baseline-seeds"):
        _positive(name, getattr(args, name[2:].replace("-", "_")))
    if args.gpu_fraction is not None and not 0 < args.gpu_fraction <= 1:
        raise UsageError(f"--gpu-fraction must be in (0, 1], got {args.gpu_fraction}")
    names = [n.strip() for n in args.envs.split(",") if n.strip()] if args.envs is not None else None
    if names is not None and not names:
        raise UsageError("--envs: no environment named")
    if names and args.suite == "all":
        raise UsageError("--envs picks environments of one suite; name the suite (e.g. --suite minatar)")
    chosen = suites.SUITES if args.suite == "all" else (args.suite,)
    heldout = args.heldout or suites.NUM_HELDOUT
    out = []
    for name in chosen:
        spec = suites.get_suite(name)
        try:
            envs = spec.resolve_envs(names, heldout)
        except ValueError as e:
            raise UsageError(f"--envs: {e}") from None
        budget = spec.budget(args.updates, args.num_envs, args.eval_episodes)
        out.append(SuiteRequest(name, envs, args.seeds or DEFAULT_SEEDS[name], budget,
                                args.baseline_seeds or spec.baseline_seeds))
    if any(r.suite == "atari" for r in out):
        _check_atari(next(r for r in out if r.suite == "atari").envs)
    return out


def _check_atari(games) -> None:
    try:
        from ale_py import roms
    except ImportError:
        raise UsageError("--suite atari needs ale-py (pip install ale-py)") from None
    have = set(roms.get_all_rom_ids())
    missing = [g for g in games if g not in have]
    if missing:
        raise UsageError(f"--envs: no ALE ROM for {', '.join(missing)}")


def checkpoint_dir(args) -> Path:
    """The checkpoint directory of ``--checkpoint`` or ``--run-id``; UsageError when there is
    none (nothing to meta-test is a usage error, caught before work starts)."""
    from services import checkpoints
    from services.cli.common import run_directory

    if args.checkpoint is not None:
        path = Path(args.checkpoint).expanduser()
        if not path.is_dir():
            raise UsageError(f"--checkpoint {args.checkpoint}: no such directory")
    else:
        try:
            path = run_directory(args.run_id, args.tracking_uri, "--run-id")
        except RuntimeFailure as e:
            raise UsageError(str(e)) from None
    if not checkpoints.Checkpointer(path).steps():
        raise UsageError(f"{'--checkpoint' if args.checkpoint else '--run-id'} {args.checkpoint or args.run_id}: "
                         f"no checkpoint in {path}")
    return path.resolve()


def _model_source(args):
    from services import metatest, tracking
    from services.tracking import registry

    if not args.model.startswith("models:/"):
        raise UsageError(f"--model {args.model}: expected models:/NAME@ALIAS or models:/NAME/VERSION")
    uri = args.tracking_uri or paths.default_tracking_uri()
    tracking.connect(uri)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = registry.download_eta(args.model, uri, Path(tmp))
        except Exception as e:
            raise RuntimeFailure(f"--model {args.model}: {one_line(e, 200)}") from None
        return metatest.load_eta_file(path)


def load_source(args):
    from services import metatest

    if getattr(args, "model", None) is not None:
        return _model_source(args)
    if getattr(args, "eta", None) is not None:
        path = Path(args.eta).expanduser()
        if not path.is_file():
            raise UsageError(f"--eta {args.eta}: no such file")
        try:
            return metatest.load_eta_file(path)
        except ValueError as e:
            raise UsageError(f"--eta {args.eta}: {e}") from None
    if args.checkpoint is None and args.run_id is None:
        return None
    which = args.which
    if which not in ("best", "latest"):
        try:
            which = int(which)
        except ValueError:
            raise UsageError(f"--which {args.which!r}: expected best, latest or a meta-step number") from None
    return metatest.load_checkpoint(checkpoint_dir(args), which)


# -- the run ----------------------------------------------------------------------------------


def run(args) -> int:
    requests = _requests(args)
    out_path = check_writable("--json", args.json) if args.json else None
    if args.address is not None and args.in_process:
        raise UsageError("--address and --in-process exclude each other")
    source = load_source(args)
    if source is None:
        if not args.untrained:
            raise UsageError("name the η to test: --checkpoint DIR, --run-id ID, --eta FILE or --model URI (or --untrained)")
        source = _default_source()
    if args.untrained:
        try:
            source = source.untrained()
        except ValueError as e:
            raise UsageError(f"--untrained: {e}") from None
    method = args.method or source.method

    client = run_id = uri = None
    if not args.no_mlflow:
        from services import tracking

        uri = args.tracking_uri or _training_store(source) or paths.default_tracking_uri()
        if paths.sqlite_path(uri) is not None and uri == paths.default_tracking_uri():
            paths.groove_home().mkdir(parents=True, exist_ok=True)
        client = tracking.connect(uri)

    started_ray = False
    if not args.in_process:
        with warnings.catch_warnings():
            # JAX is imported by then (the suites were checked); Ray's forked helpers never run JAX.
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            started_ray = connect_ray(args.address)
    # Ctrl-C or SIGTERM (`ray job stop`) ends the run as KILLED, in one line; without this
    # Ray's handler answers SIGTERM with a stack dump and an abort.
    stop_signals = contextlib.ExitStack()
    stop_signals.enter_context(interrupt_on_stop_signals())
    status = "FAILED"
    try:
        if client is not None:
            run_id = _start_run(client, uri, args, requests, source, method)
            print(f"groove metatest: MLflow run {run_id} ({uri})", flush=True)
        results = _run_all(args, requests, source, method)
        for r in results.values():
            print(_table(r), flush=True)
            print(flush=True)
        payload = results[requests[0].suite] if len(results) == 1 else results
        if out_path is not None:
            from services.metatest import write_json

            try:
                write_json(out_path, payload)
            except OSError as e:
                raise RuntimeFailure(f"could not write {args.json}: {e.strerror or e}") from None
        files = _artifacts(results, payload, run_id)
        print(f"groove metatest: plots in {files[0].parent}", flush=True)
        if client is not None:
            from services.metatest import log_results

            log_results(client, run_id, results, files)
        status = "FINISHED"
        return 0
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    except (UsageError, RuntimeFailure):
        raise
    except Exception as e:  # a bug or an environment failing: one line, the traceback on disk
        raise logged_failure("metatest", e, paths.groove_home() / "metatest" / "error.log") from None
    finally:
        if client is not None and run_id is not None:
            try:
                client.set_terminated(run_id, status)
            except Exception:
                pass
        if started_ray:
            import ray

            ray.shutdown()
        stop_signals.close()


def _table(result) -> str:
    from services.metatest import format_table

    return format_table(result)


def _default_source():
    """Without a checkpoint, ``--untrained`` uses the default preset's rule and seed."""
    from services.config import job as config
    from services.metatest import Source

    job = config.resolve()
    return Source(rule=job.lpg, eta=None, method="untrained", seed=job.seed)


def _training_store(source) -> str | None:
    """The training run's MLflow store, when this machine has it. An η file is portable: an
    older one may name a sqlite store of the machine it was trained on, which is not here, and
    its result then goes to the default store, as a run of its own unless its training run is
    there too (a store that is here but unreadable still fails)."""
    uri = source.tracking_uri
    db = paths.sqlite_path(uri) if uri else None
    if db is not None and not db.parent.is_dir():
        return None
    return uri


def _start_run(client, uri, args, requests, source, method) -> str:
    from services.metatest import start_mlflow_run

    suite = args.suite
    params = {
        "suite": suite,
        "method": method,
        "checkpoint": source.checkpoint or "",
        "step": source.step if source.step is not None else "",
        "untrained": args.untrained,
        "updates": args.updates or "default",
    }
    for r in requests:
        params[f"{r.suite}.envs"] = ",".join(r.envs)[:480]
        params[f"{r.suite}.seeds"] = r.seeds
        params[f"{r.suite}.num_envs"] = r.budget.num_envs
    tags = {"groove.kind": "metatest", "groove.method": method}
    name = f"metatest-{suite}-{method}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        return start_mlflow_run(client, uri, parent_run_id=source.run_id, experiment=source.experiment or EXPERIMENT,
                                run_name=name, params=params, tags=tags)
    except Exception as e:
        raise RuntimeFailure(f"could not create the MLflow run in {uri}: {one_line(e, 240)}") from None


def _run_all(args, requests, source, method) -> dict:
    from services import metatest
    from services.cli.common import progress_bar
    from services.metatest.baseline_cache import BaselineCache

    setup_jax_cache()
    executor = metatest.InProcessExecutor() if args.in_process else metatest.RayExecutor(args.gpu_fraction)
    cache = BaselineCache()
    plan = metatest.plan(requests, source.rule, cache, args.seeds_per_task)
    total = len(plan.rule_tasks) + len(plan.baseline_tasks)
    info = {"checkpoint": source.checkpoint, "method": method, "source": source.describe()}
    with progress_bar(total, "metatest", unit="task", delay=0.5) as bar:
        def done(task):
            bar.set_postfix_str(f"{task.suite}/{task.env}{'' if task.uses_eta else ' (A2C)'}", refresh=False)
            bar.update(1)

        return metatest.run_metatest(requests, source.rule, source.eta, executor, cache,
                                     seeds_per_task=args.seeds_per_task, on_done=done, info=info)


def _artifacts(results, payload, run_id) -> list[Path]:
    from services.metatest import write_json, write_plots

    directory = paths.groove_home() / "metatest" / (run_id or time.strftime("%Y%m%d-%H%M%S"))
    directory.mkdir(parents=True, exist_ok=True)
    files = [directory / "metatest.json"]
    write_json(files[0], payload)
    for r in results.values():
        files += write_plots(r, directory)
    return files


def run_export(args) -> int:
    out = check_writable("--out", args.out)
    from groove_core.portable import export_eta

    source = load_source(args)
    try:
        export_eta(out, source.rule, source.eta, source.provenance())
    except OSError as e:
        raise RuntimeFailure(f"could not write {args.out}: {e.strerror or e}") from None
    print(f"groove export-eta: wrote {out} (meta-step {source.step}, method {source.method})", file=sys.stdout)
    return 0
