"""The edges of a bare `groove train` (the installed console script, starting its own Ray):
its embedded cluster listens on loopback only, and a Ray token handed to it in
``RAY_AUTH_TOKEN`` is written nowhere — not in the MLflow store, not in groove's files or
output, not in the Ray session's logs."""

from __future__ import annotations

import ipaddress
import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import jax
import psutil


def _tree(pid: int) -> list[psutil.Process]:
    try:
        root = psutil.Process(pid)
        return [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _listening(procs: list[psutil.Process]) -> set[tuple[str, str, int]]:
    """``(process name, address, port)`` of every TCP listener and bound UDP socket."""
    found = set()
    for p in procs:
        try:
            name = p.name()
            conns = p.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
        for c in conns:
            if c.status == psutil.CONN_LISTEN or (c.status == psutil.CONN_NONE and c.laddr):
                found.add((name, c.laddr.ip, c.laddr.port))
    return found


def _loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address.split("%")[0])
    # gRPC listens on IPv6 sockets: 127.0.0.1 shows as ::ffff:127.0.0.1.
    return (getattr(ip, "ipv4_mapped", None) or ip).is_loopback


def _files(*roots: Path) -> list[Path]:
    return [p for root in roots if root.exists() for p in root.rglob("*") if p.is_file() and not p.is_symlink()]


def test_a_bare_run_listens_on_loopback_only_and_writes_its_token_nowhere(tmp_path):
    token = "groovetok" + secrets.token_hex(24)  # distinctive: it cannot occur by chance
    home = tmp_path / "home"
    # Short: Ray's unix socket paths live under it (a 107-byte limit).
    ray_tmp = Path(tempfile.mkdtemp(prefix="gsec-", dir="/tmp"))
    exe = shutil.which("groove") or str(Path(sys.executable).parent / "groove")
    # A new user's environment: no RAY_* (the session cluster's fixture sets
    # RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 here, which alone would keep Ray on loopback).
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "MLFLOW_TRACKING"))}
    env.update(GROOVE_HOME=str(home / "groove"), HOME=str(home), RAY_TMPDIR=str(ray_tmp), PYTHONUNBUFFERED="1",
               RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token,
               JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir or "")
    proc = subprocess.Popen([exe, "train", "--preset", "smoke", "--max-steps", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    seen: set[tuple[str, str, int]] = set()
    done = threading.Event()

    def watch():  # the cluster's sockets while the run lives (its actors come and go)
        while not done.wait(0.2):
            seen.update(_listening(_tree(proc.pid)))

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        out, err = proc.communicate(timeout=600)
    finally:
        done.set()
        watcher.join()
        if proc.poll() is None:
            proc.kill()
    try:
        assert proc.returncode == 0, err[-3000:]
        # Ray was there: its GCS and raylet listen (a run that used no sockets proves nothing).
        names = {name for name, _, _ in seen}
        assert {"gcs_server", "raylet"} <= names, seen
        public = {s for s in seen if not _loopback(s[1])}
        assert not public, f"the embedded cluster listens beyond loopback: {sorted(public)}"

        from mlflow import MlflowClient

        run_id = re.search(r"MLflow run ([0-9a-f]{32})", out).group(1)
        run = MlflowClient(f"sqlite:///{home / 'groove' / 'mlflow.db'}").get_run(run_id)
        assert run.data.params and run.data.tags  # the store holds the run's params and tags
        for key, value in {**run.data.params, **run.data.tags}.items():
            assert token not in value, key
        assert token not in out and token not in err
        # Every file the run wrote: the store (sqlite and artifacts), checkpoints, spool and
        # logs under the groove home, whatever landed in HOME, and the Ray session (its logs).
        files = _files(home, ray_tmp)
        assert any(p.name == "mlflow.db" for p in files) and any(p.suffix in (".out", ".err", ".log") for p in
                                                                   _files(ray_tmp)), "nothing scanned"
        needle = token.encode()
        leaks = [str(p) for p in files if needle in p.read_bytes()]
        assert not leaks, f"the Ray token was written to {leaks}"
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
