"""`groove sync`: send what a run still owes its MLflow store.

    groove sync RUN_ID [--tracking-uri URI]
    groove sync --checkpoint-dir DIR [--tracking-uri URI]

A run whose store was away when it ended keeps its unsent metric values, artifacts and
final status in its checkpoint directory (`services.tracking.spool`). This sends them, sets the
status the run ended with, and empties the spool. It is idempotent: rows the store
already holds are not sent again, and a second call finds nothing to send.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

from pathlib import Path

from services.cli.common import register_run, run_directory, validated_steps
from services.runtime import paths
from services.runtime.errors import RuntimeFailure, UsageError, one_line


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sync",
        help="send a run's unsent metrics, artifacts and final status to MLflow",
        description="Send what a run could not send while its MLflow store was away: metric values, "
        "artifacts and the status it ended with. Safe to repeat.",
    )
    p.add_argument("run_id", nargs="?", metavar="RUN_ID", help="the run (its checkpoints under the groove home, or where its tag says)")
    p.add_argument("--checkpoint-dir", metavar="DIR", default=None, help="the run's checkpoint directory instead of RUN_ID")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: the one the run used)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="seconds to wait for the store (default 120)")
    p.set_defaults(run=run)


def run(args) -> int:
    from services import tracking
    from services.tracking.spool import Spool

    if (args.run_id is None) == (args.checkpoint_dir is None):
        raise UsageError("groove sync: give either RUN_ID or --checkpoint-dir DIR")
    if args.timeout <= 0:
        raise UsageError(f"--timeout {args.timeout:g}: must be > 0")
    if args.checkpoint_dir is not None:
        directory = Path(args.checkpoint_dir).expanduser()
        if not directory.is_dir():
            raise RuntimeFailure(f"--checkpoint-dir {args.checkpoint_dir}: no such directory")
    else:
        directory = run_directory(args.run_id, args.tracking_uri, "groove sync")
    spool = Spool(directory)
    record = spool.read_record()
    if record is None:
        raise RuntimeFailure(f"{directory}: no tracking record ({spool.record.name}); not the directory of a groove run")
    run_id = record["run_id"]
    if args.run_id is not None and args.run_id != run_id:
        raise UsageError(f"groove sync {args.run_id}: {directory} belongs to run {run_id}")
    if not spool.owes():
        print(f"groove sync: run {run_id}: nothing to send", flush=True)
        return 0
    uri = args.tracking_uri or record.get("tracking_uri") or paths.default_tracking_uri()
    client = tracking.connect(uri)
    try:
        client.get_run(run_id)
    except Exception:
        raise RuntimeFailure(f"run {run_id} is not in the MLflow store {uri}") from None
    status = spool.owed_status()
    tracker = tracking.Tracker(client, run_id, directory, retry_s=0.5, max_retry_s=tracking.WAIT_RETRY_S)
    queued = tracker.pending
    owed = tracker.close(status, timeout=args.timeout)
    if owed:
        raise RuntimeFailure(f"MLflow at {uri}: {owed.describe()} still unsent ({tracker.last_error}); "
                             f"kept in {directory}, run groove sync again")
    dropped = queued - tracker.sent
    registered = _register(client, uri, run_id, directory, spool)
    print(f"groove sync: run {run_id}: sent {tracker.sent} metric values"
          + (f" ({dropped} already in the store)" if dropped else "")
          + (f"; marked {status}" if status else "")
          + (f"; registered η as {registered}" if registered else ""), flush=True)
    return 0


def _register(client, uri: str, run_id: str, directory: Path, spool) -> str | None:
    """The registration the run's end could not make (its store was away), if it owes one."""
    name = spool.owed_registration()
    if name is None:
        return None
    from services.retention import Validation
    from services.tracking.registry import RunRegistrar

    artifacts = directory / "artifacts"
    registrar = RunRegistrar(client, uri, run_id, name, artifacts, artifacts / "config.yaml",
                             validated=validated_steps(Validation(directory)))
    try:
        done = register_run(registrar, directory)
    except Exception as e:
        raise RuntimeFailure(f"could not register run {run_id}'s η as {name!r}: {one_line(e, 200)}") from None
    spool.registered()
    return ", ".join(f"models:/{name}@{a} (version {v})" for a, v in done)
