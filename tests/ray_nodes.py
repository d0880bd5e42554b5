"""A real multi-node Ray cluster on this machine, for tests that remove nodes from it.

A head and worker nodes, each with its own raylet, object store and resources, all on
127.0.0.1, with Ray's token authentication on (a private token file). The cluster runs
in a process of its own, this file run as a script, because the test session's cluster
is attached in-process; `RayNodes` starts it and sends it one JSON command a line.

Why `ray.cluster_utils.Cluster` and not several `ray start`: Ray 2.60 keeps a node on
127.0.0.1 only in its single-machine mode (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``), and
in that mode `ray start --address` refuses to start a worker node; with the mode off,
``--node-ip-address 127.0.0.1`` is swapped for the machine's routable address. `Cluster`
starts the same processes without that check.

Removing a node is a crash: SIGKILL to every process of the node (raylet, object store,
agents) and to its worker processes — the actors on it. Those are children of the raylet
in process groups of their own: left alone they outlive it and go on answering calls.
Each node gets a custom resource of its own name only so that a test can tell the nodes
apart; no actor asks for one.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


class RayNodes:
    """The client side: ``RayNodes(root, {"node_a": 2, "node_b": 2}, head_cpus=0).start()``."""

    def __init__(self, root: Path, workers: dict[str, float], head_cpus: float = 0,
                 gpus: dict[str, float] | None = None):
        self.root = root
        self.token = root / "token"
        self.token.write_text(secrets.token_hex(32))
        self.token.chmod(0o600)
        self.spec = {"head_cpus": head_cpus, "workers": workers, "gpus": gpus or {}}  # gpus: node -> GPUs declared
        self.proc: subprocess.Popen | None = None
        self.address: str | None = None
        self.node_ids: dict[str, str] = {}

    def env(self, **extra) -> dict:
        """The environment of a client of this cluster: its token, no other Ray settings,
        and the single-machine mode that keeps a driver on 127.0.0.1."""
        env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_AUTH", "RAY_ADDRESS"))}
        env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(self.token), RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
                   PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}",
                   # Cache even quick compiles, as the test session does (tests/conftest.py):
                   # every process of a run, its actors too, compiles the same functions.
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
        env.update(extra)
        return env

    def start(self) -> "RayNodes":
        log = open(self.root / "nodes.log", "w")
        self.proc = subprocess.Popen([sys.executable, __file__, str(self.root), json.dumps(self.spec)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                                     env=self.env(), start_new_session=True)
        log.close()
        reply = self._reply()
        self.address, self.node_ids = reply["address"], reply["nodes"]
        return self

    def _reply(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the cluster process ended; see {self.root / 'nodes.log'}:\n"
                               + (self.root / "nodes.log").read_text()[-3000:])
        return json.loads(line)

    def _ask(self, **command) -> dict:
        self.proc.stdin.write(json.dumps(command) + "\n")
        self.proc.stdin.flush()
        return self._reply()

    def kill(self, name: str) -> float:
        """Remove node ``name`` as a crash would; returns the time (time.time()) of the kill."""
        return self._ask(op="kill", node=name)["at"]

    def add(self, name: str, cpus: float, gpus: float = 0) -> None:
        self.node_ids[name] = self._ask(op="add", node=name, cpus=cpus, gpus=gpus)["id"]

    def actors(self) -> list[dict]:
        """Every actor the cluster has had: ``class``, ``repr`` (the actor's ``__repr__``),
        ``node`` (a node name), ``state``, ``cpus`` (what it asked for), ``pid`` (0: it
        never ran) and ``start_ms`` (when it started, ms since the epoch)."""
        names = {v: k for k, v in self.node_ids.items()}
        return [dict(a, node=names.get(a["node"], a["node"])) for a in self._ask(op="actors")["actors"]]

    def listening(self) -> list[str]:
        """The local addresses of the TCP sockets the cluster's processes listen on."""
        pids = {f"pid={p}," for p in _descendants([self.proc.pid])}
        out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
        return [line.split()[3] for line in out.splitlines() if any(p in line for p in pids)]

    def alive_workers(self) -> list[str]:
        return [n for n in self._ask(op="nodes")["nodes"] if n != "head"]

    def stop(self) -> None:
        if self.proc is None:
            return
        try:
            self._ask(op="stop")
            self.proc.wait(timeout=60)
        except (OSError, ValueError, RuntimeError, subprocess.TimeoutExpired):
            pass
        try:  # whatever of that process group is left
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc = None


# -- the cluster process -----------------------------------------------------------------


def _descendants(pids: list[int]) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], list(pids)
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def _actors(cluster) -> list[dict]:
    from ray.core.generated import gcs_pb2

    rows = []
    for raw in cluster.global_state._connect_and_get_accessor().get_actor_table(None, None):
        a = gcs_pb2.ActorTableData.FromString(raw)
        rows.append({"class": a.class_name, "repr": a.repr_name, "node": a.address.node_id.hex(),
                     "state": gcs_pb2.ActorTableData.ActorState.Name(a.state), "pid": a.pid, "start_ms": a.start_time,
                     "cpus": float(a.required_resources.get("CPU", 0.0)),
                     "gpus": float(a.required_resources.get("GPU", 0.0))})
    return rows


def _serve(root: Path, spec: dict) -> None:
    import time

    from ray.cluster_utils import Cluster

    def node_args(name, cpus, gpus=0):
        return dict(num_cpus=cpus, num_gpus=gpus, resources={name: 1}, node_ip_address="127.0.0.1",
                    object_store_memory=80 * 2**20)

    cluster = Cluster(initialize_head=True, head_node_args=dict(
        node_args("head", spec["head_cpus"]), include_dashboard=False, temp_dir=str(root / "ray")))
    nodes = {"head": cluster.head_node}
    for name, cpus in spec["workers"].items():  # started together, then waited for
        nodes[name] = cluster.add_node(wait=False, **node_args(name, cpus, spec["gpus"].get(name, 0)))
    cluster.wait_for_nodes(timeout=120)

    def say(**reply):
        print(json.dumps(reply), flush=True)

    say(address=cluster.address, nodes={k: n.node_id for k, n in nodes.items()})
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["op"] == "kill":
            node = nodes.pop(cmd["node"])
            at = time.time()
            for pid in _descendants([p.process.pid for ps in node.all_processes.values() for p in ps]):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            cluster.remove_node(node, allow_graceful=False)  # its bookkeeping; nothing of it runs now
            say(at=at)
        elif cmd["op"] == "add":
            nodes[cmd["node"]] = cluster.add_node(**node_args(cmd["node"], cmd["cpus"], cmd.get("gpus", 0)))
            say(id=nodes[cmd["node"]].node_id)
        elif cmd["op"] == "actors":
            say(actors=_actors(cluster))
        elif cmd["op"] == "nodes":
            say(nodes=sorted(nodes))
        elif cmd["op"] == "stop":
            break
    cluster.shutdown()
    say(stopped=True)


if __name__ == "__main__":
    _serve(Path(sys.argv[1]), json.loads(sys.argv[2]))
