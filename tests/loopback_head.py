"""A Ray head of its own on 127.0.0.1 (`ray start --head --block`), token auth on, for
tests that run `groove train` against a cluster in subprocesses and kill its processes.

Private ``--temp-dir``, private token file, free ports and its own process group, so it
touches neither the test session's cluster nor anyone else's; it is stopped by signalling
that process group, never with ``ray stop`` (which stops every Ray on the machine). Its
actors are found by walking the process tree below it: Ray names an actor's process
``ray::<Class>`` (``ray::<Class>.<method>`` while a call runs).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent  # the venv whose `ray` and `groove` the cluster runs


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra) -> dict:
    """This environment without any Ray auth or address settings, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_AUTH", "RAY_ADDRESS"))}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env.update(extra)
    return env


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):  # gone meanwhile
            continue
        tree.setdefault(ppid, []).append(int(d))
    return tree


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


class LoopbackHead:
    """``ray start --head`` on 127.0.0.1 with ``num_cpus`` CPUs; ``env`` (extra variables)
    reaches every worker process it starts."""

    def __init__(self, num_cpus: int = 2, env: dict | None = None):
        self.root = Path(tempfile.mkdtemp(prefix="groove-head-", dir="/tmp"))  # short: Ray's socket paths
        token = self.root / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        self.auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token), "HOME": str(self.root)}
        port = free_port()
        self.address = f"127.0.0.1:{port}"
        cmd = [
            str(BIN / "ray"), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
            f"--port={port}", f"--temp-dir={self.root / 'ray'}", f"--num-cpus={num_cpus}",
            "--include-dashboard=false", f"--ray-client-server-port={free_port()}",
            f"--dashboard-agent-listen-port={free_port()}", f"--dashboard-agent-grpc-port={free_port()}",
            f"--runtime-env-agent-port={free_port()}", f"--metrics-export-port={free_port()}",
            f"--node-manager-port={free_port()}", f"--object-manager-port={free_port()}",
            "--disable-usage-stats",
        ]
        self.log_path = self.root / "head.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=clean_env(**self.auth, **(env or {})), start_new_session=True)

    def client_env(self, **extra) -> dict:
        """The environment of a client of this head (`groove train --address`)."""
        return clean_env(**self.auth, **extra)

    def wait_ready(self, timeout: float = 180.0) -> None:
        """Until the raylet runs and the GCS port answers."""
        host, port = self.address.split(":")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ray start exited {self.proc.returncode}: {self.log_path.read_text()[-3000:]}")
            if any("raylet" in _cmdline(p).split(" ")[0] for p in self.descendants()):
                try:
                    with socket.create_connection((host, int(port)), timeout=2):
                        return
                except OSError:
                    pass
            time.sleep(0.5)
        raise RuntimeError(f"Ray head not ready after {timeout} s: {self.log_path.read_text()[-3000:]}")

    def descendants(self) -> list[int]:
        tree, out, todo = _children(), [], [self.proc.pid]
        while todo:
            for c in tree.get(todo.pop(), []):
                out.append(c)
                todo.append(c)
        return out

    def actor_pids(self, cls: str) -> list[int]:
        """PIDs of this cluster's live actors of class ``cls``, sorted."""
        return sorted(p for p in self.descendants()
                      if _cmdline(p).split(" ")[0] in (f"ray::{cls}",) or _cmdline(p).startswith(f"ray::{cls}."))

    def stop(self) -> None:
        try:  # a graceful stop, then whatever of that group is left
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self._log.close()
        shutil.rmtree(self.root, ignore_errors=True)
