"""The campaign's runs as Ray Jobs: a private loopback head for the embedded default, or a
cluster's job server, and the client that submits to either.

Why Ray Jobs (and not Tune's trial scheduler): a run *is* a `groove train` process, the same
command a user runs, with its own driver, its log in `ray job logs`, and its actors placed
by Ray; a job's ``working_dir`` ships the registered commit's tree to whichever host runs
it, so every run trains at that commit while the checkout moves on; and a job outlives
the client that submitted it, so a campaign driver that dies loses nothing: run again, it
finds its jobs by their submission ids. Tune would wrap each run in a trial actor around a
process that is itself a Ray driver, and its own experiment state would duplicate what the
MLflow runs and the checkpoints already record.

Ray places a job's driver where its entrypoint resources are free. A run asks for one unit
of the custom resource ``groove_run``, which every node that may host a run declares
(``ray start --resources '{"groove_run": N}'``; the embedded head has 1, so runs go one at a
time there). The campaign never submits more jobs than the cluster has units, so none
sits in Ray's queue past its start timeout.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from services.runtime.errors import RuntimeFailure

RUN_RESOURCE = "groove_run"
ACTIVE = ("PENDING", "RUNNING")
# What `ray job stop` waits between SIGTERM and SIGKILL: a run finishes its meta-step and
# writes a checkpoint in that time (docs/cluster.md).
STOP_WAIT_S = "120"
EXCLUDES = ["docs/results", ".git", "*.groove", "tests"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _answers(url: str) -> bool:
    try:
        urllib.request.urlopen(f"{url}/api/version", timeout=3)
        return True
    except urllib.error.HTTPError:
        return True  # refusing us is an answer
    except OSError:
        return False


class LocalHead:
    """A Ray head of the campaign's own on 127.0.0.1: private temp dir, token and ports, its
    own session, one ``groove_run``. It outlives the `groove campaign run` that started it (so
    do its jobs); the next one finds it through ``state`` and stops it when the campaign is done."""

    def __init__(self, state: dict):
        self.state = state  # {"url", "pid", "root", "token"}: kept in this machine's campaign pointer

    @classmethod
    def attach_or_start(cls, state: dict | None, cpus: int | None = None, runs: int = 1) -> tuple["LocalHead", bool]:
        if state and _pid_alive(state.get("pid")) and _answers(state["url"]):
            return cls(state), False
        return cls.start(cpus, runs), True

    @classmethod
    def start(cls, cpus: int | None = None, runs: int = 1) -> "LocalHead":
        root = Path(tempfile.mkdtemp(prefix="groove-campaign-", dir="/tmp"))  # short: Ray's socket paths
        token = root / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        dashboard = _free_port()
        bin_dir = Path(sys.executable).parent
        cmd = [str(bin_dir / "ray"), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
               f"--port={_free_port()}", f"--temp-dir={root / 'ray'}", f"--num-cpus={cpus or os.cpu_count() or 1}",
               f"--resources={json.dumps({RUN_RESOURCE: runs})}", "--include-dashboard=true",
               "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard}", f"--ray-client-server-port={_free_port()}",
               f"--dashboard-agent-listen-port={_free_port()}", f"--dashboard-agent-grpc-port={_free_port()}",
               f"--runtime-env-agent-port={_free_port()}", f"--metrics-export-port={_free_port()}",
               "--disable-usage-stats"]
        env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_AUTH", "RAY_ADDRESS"))}
        env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token), RAY_JOB_STOP_WAIT_TIME_S=STOP_WAIT_S,
                   # Ray's single-machine mode: without it `--node-ip-address 127.0.0.1` is swapped
                   # for the machine's routable address, and every server of the head binds there.
                   RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
                   PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}")
        log = open(root / "head.log", "w")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                stdin=subprocess.DEVNULL)
        log.close()
        url = f"http://127.0.0.1:{dashboard}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not _answers(url):
            time.sleep(0.5)
        if proc.poll() is not None or not _answers(url):
            tail = (root / "head.log").read_text()[-400:].strip().splitlines()
            stop_tree(proc.pid)
            raise RuntimeFailure(f"the campaign's local Ray head did not start ({tail[-1] if tail else 'no output'}); "
                                 f"log in {root / 'head.log'}")
        return cls({"url": url, "pid": proc.pid, "root": str(root), "token": str(token)})

    def client(self) -> "Jobs":
        return Jobs(self.state["url"], Path(self.state["token"]).read_text().strip())

    def stop(self) -> None:
        stop_tree(self.state["pid"])


class Jobs:
    """Ray's job server, by its HTTP address (a cluster's dashboard, e.g. http://head:8265)."""

    def __init__(self, url: str, token: str | None = None):
        import logging

        from ray.job_submission import JobSubmissionClient

        for name in list(logging.root.manager.loggerDict):  # Ray's packaging INFO lines, several per submission
            if name.startswith("ray"):
                logging.getLogger(name).setLevel(logging.WARNING)
        token = token or os.environ.get("RAY_AUTH_TOKEN") or _token_file()
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self.url = url
        try:
            self.client = JobSubmissionClient(url, headers=headers)
        except Exception as e:  # ConnectionError, or Ray's own for auth and versions
            raise RuntimeFailure(f"Ray job server at {url} unreachable: {' '.join(str(e).split())[:200]}") from None

    def run_units(self) -> int:
        """How many runs the cluster holds at once: its ``groove_run`` units (0 when none is declared)."""
        request = urllib.request.Request(f"{self.url}/api/v0/nodes", headers=self.client._headers)
        try:
            with urllib.request.urlopen(request, timeout=10) as r:
                nodes = json.loads(r.read())["data"]["result"]["result"]
        except (OSError, ValueError, KeyError, TypeError):
            return 0
        return int(sum(float(n.get("resources_total", {}).get(RUN_RESOURCE, 0)) for n in nodes
                       if n.get("state") == "ALIVE"))

    def submit(self, submission_id: str, entrypoint: str, code: Path, env: dict[str, str],
               slot: bool) -> str:
        runtime_env = {"working_dir": str(code), "excludes": EXCLUDES, "env_vars": env}
        return self.client.submit_job(entrypoint=entrypoint, submission_id=submission_id, runtime_env=runtime_env,
                                      entrypoint_resources={RUN_RESOURCE: 1} if slot else None)

    def status(self, submission_id: str) -> tuple[str, str]:
        """(status, message); ("LOST", …) for a job this server does not know (its head is gone)."""
        info = self.info(submission_id)
        return info["status"], info["message"]

    def info(self, submission_id: str) -> dict:
        """``{"status", "message", "node"}``: the job's state, Ray's word on it, and the node its
        driver ran on (None before it started)."""
        try:
            info = self.client.get_job_info(submission_id)
        except RuntimeError as e:
            if "404" in str(e) or "does not exist" in str(e):
                return {"status": "LOST", "message": "the job server does not know this job (its cluster was restarted)",
                        "node": None}
            raise
        status = str(info.status.value if hasattr(info.status, "value") else info.status)
        return {"status": status, "message": info.message or "", "node": getattr(info, "driver_node_id", None)}

    def stop(self, submission_id: str) -> None:
        try:
            self.client.stop_job(submission_id)
        except RuntimeError:
            pass

    def logs(self, submission_id: str) -> str:
        try:
            return self.client.get_job_logs(submission_id)
        except RuntimeError:
            return ""


def _token_file() -> str | None:
    path = os.environ.get("RAY_AUTH_TOKEN_PATH") or str(Path.home() / ".ray" / "auth_token")
    try:
        return Path(path).read_text().strip() or None
    except OSError:
        return None


# -- processes ----------------------------------------------------------------------------------


def _pid_alive(pid) -> bool:
    if not pid:
        return False
    try:
        os.kill(int(pid), 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (Ray puts its workers in sessions of their own, so a
    process group does not reach them)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def stop_tree(pid: int, grace_s: float = 10.0) -> None:
    """SIGTERM ``pid`` and everything below it, then SIGKILL what is left after ``grace_s``."""
    procs = [pid, *descendants(pid)]
    for p in procs:
        try:
            os.kill(p, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(_pid_alive(p) and not _zombie(p) for p in procs):
        time.sleep(0.2)
    for p in [*procs, *descendants(pid)]:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True
