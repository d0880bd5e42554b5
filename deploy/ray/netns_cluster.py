"""A Ray cluster of separate hosts on one Linux machine: network namespaces on a bridge.

    sudo python deploy/ray/netns_cluster.py [--name grv] [--workers 2] [--gpus 8] [--tracking] [--relay HOST] up
    sudo python deploy/ray/netns_cluster.py exec HOST -- CMD ...   # e.g. exec client -- ray status
    sudo python deploy/ray/netns_cluster.py cut HOST | mend HOST | slow HOST DELAY_MS RATE
    sudo python deploy/ray/netns_cluster.py [--name grv] down

The recipe of docs/cluster.md (a head with token authentication, eight-GPU workers that
join it, a client that submits), on hosts that have their own addresses, so links can be
cut and slowed the way a network fails. Each host is a network namespace with one veth
into a switch namespace that holds the bridge; nothing is added to the machine's own
namespace, and every address is in the test range `SUBNET`, reachable only between these
namespaces. A host named by ``--relay`` gets its link through `link_delay.py` instead (two TAP
devices and a relay between them), so that ``slow`` can delay it on a kernel without netem.
Roles, in address order:

    head     ray start --head, no GPUs, token auth, dashboard and job API on its own address
    w1, w2   ray start --address HEAD:6379 --num-gpus 8 --resources '{"groove_run": 1}', each with its own --temp-dir
    mlflow   (with --tracking) PostgreSQL, and an MLflow tracking server on it that serves
             the artifacts, as deploy/mlflow configures them (no Ray node)
    client   no Ray node: ray job submit / ray job logs / ray status from here

The GPUs are declared, not present: learners ask for ``num_gpus`` as on the real cluster,
so placement and Ray's ``CUDA_VISIBLE_DEVICES`` are the real thing, and JAX runs on the CPU.

Stopping never uses ``ray stop`` (it ends every Ray process on the machine, other
clusters' too): ``down`` kills the processes *inside this cluster's namespaces*
(``ip netns pids``), then removes the namespaces, which takes their links with them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

SUBNET = "10.213.7"  # /24, private, owned by this script on this machine only
HEAD_PORT, DASHBOARD_PORT = 6379, 8265
PG_PORT, MLFLOW_PORT = 5432, 5000
PG_USER = "postgres"  # the OS user PostgreSQL runs as (it refuses to run as root)
BIN = Path(sys.executable).parent


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=60)


def _bits(rate: str) -> int:
    """tc's rate spelling (``10gbit``, ``100mbit``, ``500kbit``) in bits per second."""
    for suffix, scale in (("gbit", 10**9), ("mbit", 10**6), ("kbit", 10**3), ("bit", 1)):
        if rate.endswith(suffix):
            return int(float(rate[: -len(suffix)]) * scale)
    raise ValueError(f"rate {rate!r}: expected a number and gbit, mbit, kbit or bit")


class NetnsCluster:
    """The cluster named ``name``: ``up()``, then ``exec``/``popen`` on a host, ``cut``,
    ``mend`` and ``slow`` its link, ``down()``. ``root`` holds the token, the hosts'
    Ray temp dirs and their logs."""

    def __init__(self, name: str = "grv", workers: int = 2, gpus: int = 8, cpus: int = 1,
                 root: Path | None = None, env: dict | None = None, tracking: bool = False,
                 supervised: bool = False, relayed: tuple[str, ...] = ()):
        if not name.isalnum() or len(name) > 6:
            raise ValueError("name: up to 6 letters or digits (interface names are short)")
        self.name, self.gpus, self.cpus = name, gpus, cpus
        self.hosts = ["head", *(f"w{i + 1}" for i in range(workers)), *(["mlflow"] if tracking else []), "client"]
        self.root = Path(root or f"/tmp/{name}-cluster")
        self.token = self.root / "token"
        self.extra_env = dict(env or {})
        self.procs: dict[str, subprocess.Popen] = {}
        self.supervise = supervised  # `up` starts the servers' nodes under supervise.py
        self.supervised: set[str] = set()  # the hosts whose node runs under it now
        # Hosts whose link is `link_delay.py`'s relay (TAP devices) rather than a veth, so it
        # can be delayed where the kernel has no netem (`slow` sets the relay's delay then).
        self.relayed = set(relayed)

    # -- names and addresses -----------------------------------------------------------

    def ns(self, host: str) -> str:
        return f"{self.name}-{host}"

    def address(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts.index(host) + 1}"

    @property
    def head_address(self) -> str:
        return f"{self.address('head')}:{HEAD_PORT}"

    @property
    def dashboard_url(self) -> str:
        return f"http://{self.address('head')}:{DASHBOARD_PORT}"

    def _switch(self) -> str:
        return f"{self.name}-sw"

    def _veth(self, host: str) -> tuple[str, str]:
        """(the host's end, the switch's end)."""
        i = self.hosts.index(host)
        return f"{self.name}h{i}", f"{self.name}s{i}"

    # -- the network ---------------------------------------------------------------------

    @staticmethod
    def available() -> str | None:
        """None where namespaces can be made here, else why not (one line)."""
        if shutil.which("ip") is None:
            return "the ip command (iproute2) is not installed"
        probe = f"grvprobe{os.getpid()}"
        r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
        if r.returncode:
            return f"ip netns add was refused ({r.stderr.strip() or r.returncode}); it needs root or CAP_SYS_ADMIN"
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
        return None

    def network_up(self) -> None:
        sw = self._switch()
        _run("ip", "netns", "add", sw)
        _run("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        _run("ip", "-n", sw, "link", "set", "br0", "up")
        for host in self.hosts:
            ns, (inner, outer) = self.ns(host), self._veth(host)
            _run("ip", "netns", "add", ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
            if host in self.relayed:
                self._start_relay(host)
            else:
                _run("ip", "link", "add", inner, "netns", ns, "type", "veth", "peer", "name", outer, "netns", sw)
            _run("ip", "-n", ns, "addr", "add", f"{self.address(host)}/24", "dev", inner)
            _run("ip", "-n", ns, "link", "set", inner, "up")
            _run("ip", "-n", sw, "link", "set", outer, "master", "br0")
            _run("ip", "-n", sw, "link", "set", outer, "up")

    def _delay_file(self, host: str) -> Path:
        return self.root / f"{host}-link-delay-ms"

    def _is_relayed(self, host: str) -> bool:
        """Whether the host's link is a relay: this object made it, or another did (the
        script's `up --relay`, then `slow` in a later call): its delay file is there."""
        return host in self.relayed or self._delay_file(host).exists()

    def _start_relay(self, host: str) -> None:
        """The host's link as `link_delay.py`'s two TAP devices (named as the veth ends would
        be), its relay run in the switch's namespace, at no delay until `slow` sets one."""
        inner, outer = self._veth(host)
        self._delay_file(host).write_text("0")
        with open(self.root / f"{host}-link.log", "ab") as log:
            relay = subprocess.Popen(
                ["ip", "netns", "exec", self._switch(), sys.executable, str(Path(__file__).with_name("link_delay.py")),
                 "--host-ns", self.ns(host), "--host-dev", inner, "--switch-ns", self._switch(),
                 "--switch-dev", outer, "--delay-file", str(self._delay_file(host))],
                stdout=subprocess.PIPE, stderr=log, text=True, start_new_session=True)
        self.procs[f"{host}-link"] = relay
        if relay.stdout.readline().strip() != "ready":  # it prints that, or ends
            tail = (self.root / f"{host}-link.log").read_text(errors="replace").strip().splitlines()[-1:]
            raise RuntimeError(f"the relay of {host}'s link did not start: {tail}")

    def cut(self, host: str) -> None:
        """The host's link goes down (its processes go on running)."""
        _run("ip", "-n", self._switch(), "link", "set", self._veth(host)[1], "down")

    def mend(self, host: str) -> None:
        _run("ip", "-n", self._switch(), "link", "set", self._veth(host)[1], "up")

    def slow(self, host: str, delay_ms: float, rate: str = "1gbit") -> None:
        """The host's link carries ``rate`` each way (tc on both ends of its veth: the host's
        end shapes what it sends, the switch's end what it receives) and, when ``delay_ms``
        is above 0, every packet the host sends waits that long (so a round trip to an
        unslowed host takes ``delay_ms`` more). A rate alone is a token bucket (tbf); a
        delay needs netem, which some kernels lack (`has_netem`): then this raises."""
        relayed = self._is_relayed(host)
        if delay_ms > 0 and not relayed and not self.has_netem():
            raise RuntimeError("this kernel has no netem qdisc (sch_netem), so no delay can be added to a veth; "
                               "a rate alone works (tbf): slow HOST 0 RATE; or relay the host's link "
                               "(up --relay HOST)")
        if relayed:
            self._set_relay_delay(host, delay_ms)
        inner, outer = self._veth(host)
        for ns, dev, delay in ((self.ns(host), inner, 0 if relayed else delay_ms), (self._switch(), outer, 0)):
            if delay > 0:
                shape = ["netem", "delay", f"{delay}ms", "rate", rate]
            else:  # a bucket of 1 ms at the rate (at least 64 KB), so a burst cannot carry a whole message
                shape = ["tbf", "rate", rate, "burst", str(max(64 * 1024, _bits(rate) // 8 // 1000)),
                         "latency", "1s"]
            _run("ip", "netns", "exec", ns, "tc", "qdisc", "replace", "dev", dev, "root", *shape)

    def _set_relay_delay(self, host: str, delay_ms: float) -> None:
        """The relay's delay: it rereads its file on SIGHUP. It is found among the switch
        namespace's processes, so a second object (the script's ``slow``) reaches it too."""
        self._delay_file(host).write_text(f"{delay_ms:g}")
        mark = f"--host-ns\0{self.ns(host)}\0"
        for pid in self._pids_in(self._switch()):
            try:
                if mark in Path(f"/proc/{pid}/cmdline").read_text():
                    os.kill(pid, signal.SIGHUP)
            except (OSError, ProcessLookupError):
                pass

    @staticmethod
    def has_netem() -> bool:
        """Whether this kernel has tc's netem qdisc (tried on a probe namespace's loopback)."""
        probe = f"grvnetem{os.getpid()}"
        _run("ip", "netns", "add", probe)
        try:
            add = _run("ip", "netns", "exec", probe, "tc", "qdisc", "replace", "dev", "lo", "root",
                       "netem", "delay", "0ms", check=False)
        finally:
            _run("ip", "netns", "del", probe, check=False)
        return add.returncode == 0

    def unslow(self, host: str) -> None:
        if self._is_relayed(host):
            self._set_relay_delay(host, 0)
        inner, outer = self._veth(host)
        for ns, dev in ((self.ns(host), inner), (self._switch(), outer)):
            _run("ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root", check=False)

    # -- processes -----------------------------------------------------------------------

    def env(self, **extra) -> dict:
        """A Ray process's environment here: this cluster's token and no Ray setting of the
        machine's (another host would not have them; the test session's loopback-only mode,
        RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, would refuse a second node)."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
        env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(self.token),
                   PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}", **self.extra_env)
        env.update(extra)
        return env

    def popen(self, host: str, cmd: list[str], log: str | None = None, **kw) -> subprocess.Popen:
        """``cmd`` on ``host``, in a session of its own, output to ``root/<log>.log``."""
        with open(self.root / f"{log or host}.log", "ab") as out:  # the child keeps its own copy
            return subprocess.Popen(["ip", "netns", "exec", self.ns(host), *cmd], stdout=out,
                                    stderr=subprocess.STDOUT, env=kw.pop("env", None) or self.env(),
                                    start_new_session=True, **kw)

    def exec(self, host: str, cmd: list[str], timeout: float = 120, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", self.ns(host), *cmd], capture_output=True, text=True,
                              env=kw.pop("env", None) or self.env(), timeout=timeout, **kw)

    def start_head(self) -> None:
        self.procs["head"] = self.popen("head", [
            str(BIN / "ray"), "start", "--head", "--block", f"--node-ip-address={self.address('head')}",
            f"--port={HEAD_PORT}", "--num-gpus=0", "--num-cpus=1", f"--temp-dir={self.root / 'ray-head'}",
            "--include-dashboard=true", f"--dashboard-host={self.address('head')}",
            f"--dashboard-port={DASHBOARD_PORT}", "--disable-usage-stats"])

    def start_worker(self, host: str, supervised: bool = False) -> None:
        """``ray start --block`` on ``host``, its output in ``root/<host>.log``; ``supervised``:
        under `supervise.py`, which starts the node again whenever it ends and says so in one
        line (its console: ``root/<host>-supervisor.log``; the node's output: ``root/<host>-node.log``)."""
        node = [str(BIN / "ray"), "start", "--block", f"--address={self.head_address}",
                f"--node-ip-address={self.address(host)}", f"--num-gpus={self.gpus}", f"--num-cpus={self.cpus}",
                f"--temp-dir={self.root / f'ray-{host}'}", "--disable-usage-stats",
                # each worker may host one campaign run's driver (`groove campaign run --address`)
                '--resources={"groove_run": 1}']
        if supervised:
            node = [sys.executable, str(Path(__file__).with_name("supervise.py")), "--log",
                    str(self.root / f"{host}-node.log"), "--backoff", "2", "--", *node]
        self.procs[host] = self.popen(host, node, log=f"{host}-supervisor" if supervised else None)
        (self.supervised.add if supervised else self.supervised.discard)(host)

    # -- the tracking host ------------------------------------------------------------------

    @staticmethod
    def postgres_bin() -> Path | None:
        """The directory of PostgreSQL's server programs (Debian's package), if installed."""
        found = sorted(Path("/usr/lib/postgresql").glob("*/bin/postgres"))
        return found[-1].parent if found else None

    @property
    def tracking_uri(self) -> str:
        return f"http://{self.address('mlflow')}:{MLFLOW_PORT}"

    def start_tracking(self, timeout: float = 180) -> str:
        """PostgreSQL on host ``mlflow`` (its data under ``root``, password authentication
        for the test range), then ``mlflow server`` on it with served artifacts; returns
        the tracking URI once the server answers from the client host."""
        import pwd

        pg, addr = self.postgres_bin(), self.address("mlflow")
        if pg is None:
            raise RuntimeError("PostgreSQL's server is not installed (Debian: apt-get install postgresql)")
        data, sock, pwfile = self.root / "pgdata", self.root / "pgsock", self.root / "pgpass"
        owner = pwd.getpwnam(PG_USER)
        if not data.exists():
            pwfile.write_text(secrets.token_hex(16))
            self.root.chmod(0o755)  # PostgreSQL's user must reach its files (the token stays 0600)
            for p in (data, sock):
                p.mkdir()
                os.chown(p, owner.pw_uid, owner.pw_gid)
            os.chown(pwfile, owner.pw_uid, owner.pw_gid)
            pwfile.chmod(0o600)
            _run("runuser", "-u", PG_USER, "--", str(pg / "initdb"), "-D", str(data), "-U", "mlflow",
                 f"--pwfile={pwfile}", "--auth-local=trust", "--auth-host=scram-sha-256")
            with open(data / "pg_hba.conf", "a") as f:
                f.write(f"host all all {SUBNET}.0/24 scram-sha-256\n")
        self.procs["postgres"] = self.popen("mlflow", [
            "runuser", "-u", PG_USER, "--", str(pg / "postgres"), "-D", str(data), "-p", str(PG_PORT),
            "-c", f"listen_addresses={addr}", "-c", f"unix_socket_directories={sock}"], log="postgres")
        password = pwfile.read_text().strip()
        pg_env = dict(self.env(), PGPASSWORD=password)
        deadline = time.time() + timeout
        while self.exec("mlflow", [str(pg / "pg_isready"), "-h", addr, "-p", str(PG_PORT)]).returncode:
            if time.time() > deadline:
                raise TimeoutError(f"PostgreSQL did not start; see {self.root / 'postgres.log'}")
            time.sleep(1)
        def psql(sql: str) -> subprocess.CompletedProcess:
            return self.exec("mlflow", ["psql", "-h", addr, "-p", str(PG_PORT), "-U", "mlflow", "-d", "postgres",
                                        "-tAc", sql], env=pg_env)

        if psql("SELECT 1 FROM pg_database WHERE datname = 'mlflow'").stdout.strip() != "1":
            made = psql("CREATE DATABASE mlflow")
            if made.returncode:
                raise RuntimeError(f"could not create the mlflow database: {made.stderr.strip()}")
        # The store's URI, password and all, goes in the environment, not on a command line
        # that every user of the machine can read with ps.
        store = f"postgresql://mlflow:{password}@{addr}:{PG_PORT}/mlflow"
        self.procs["mlflow"] = self.popen("mlflow", [
            str(BIN / "mlflow"), "server", "--host", addr, "--port", str(MLFLOW_PORT), "--workers", "1",
            "--serve-artifacts", "--artifacts-destination", str(self.root / "mlartifacts")], log="mlflow",
            env=self.env(MLFLOW_BACKEND_STORE_URI=store))
        probe = f"import urllib.request; urllib.request.urlopen('{self.tracking_uri}/health', timeout=5).read()"
        while self.exec("client", [sys.executable, "-c", probe], timeout=30).returncode:
            if time.time() > deadline or self.procs["mlflow"].poll() is not None:
                raise TimeoutError(f"the MLflow server did not answer; see {self.root / 'mlflow.log'}")
            time.sleep(2)
        return self.tracking_uri

    @property
    def workers(self) -> list[str]:
        return [h for h in self.hosts if h.startswith("w")]

    def resources(self) -> dict:
        """The cluster's alive nodes and total resources, asked from the client host."""
        code = ("import json, ray; ray.init(address='%s', logging_level='ERROR'); "
                "alive = sorted(n['NodeManagerAddress'] for n in ray.nodes() if n['Alive']); "
                "print('NODES', json.dumps({'nodes': alive, 'resources': ray.cluster_resources()}))"
                % self.head_address)
        r = self.exec("client", [sys.executable, "-c", code], timeout=90)
        if r.returncode:
            raise RuntimeError(f"the client could not reach the head: {r.stderr.strip().splitlines()[-1:]}")
        # Ray prints notices of its own on stdout too (lagging heartbeats during a cut).
        (line,) = [x for x in r.stdout.splitlines() if x.startswith("NODES ")]
        return json.loads(line.removeprefix("NODES "))

    def wait_for(self, nodes: int, timeout: float = 180) -> dict:
        deadline, last = time.time() + timeout, None
        while time.time() < deadline:
            try:
                last = self.resources()
                if len(last["nodes"]) >= nodes:
                    return last
            except (RuntimeError, subprocess.TimeoutExpired, json.JSONDecodeError) as e:
                last = str(e)
            time.sleep(2)
        raise TimeoutError(f"{nodes} Ray nodes not up in {timeout:.0f} s (last: {last})")

    def up(self) -> dict:
        self.root.mkdir(parents=True, exist_ok=True)
        if not self.token.exists():
            self.token.write_text(secrets.token_hex(32))
            self.token.chmod(0o600)
        self.network_up()
        self.start_head()
        self.wait_for(1)
        for host in self.workers:
            self.start_worker(host, supervised=self.supervise)
        return self.wait_for(1 + len(self.workers))

    @contextlib.contextmanager
    def running(self, start=None):
        """The cluster for a ``with`` block: what an interrupted earlier session left of it
        removed first, then ``start()`` (default `up`); `down` at the end, however the block
        ends, then the check that none of its namespaces is left."""
        self.down()
        try:
            (start or self.up)()
            yield self
        finally:
            self.down()
            listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
            left = [ns for ns in listed if ns.startswith(f"{self.name}-")]
            if left:
                raise RuntimeError(f"namespaces left after down: {left}")

    def kill_host(self, host: str, sig: int = signal.SIGKILL) -> None:
        """Every process inside ``host``'s namespace: its Ray node and all it started."""
        for pid in self._pids_in(self.ns(host)):
            self._signal(pid, sig)

    @staticmethod
    def _pids_in(namespace: str) -> list[int]:
        r = subprocess.run(["ip", "netns", "pids", namespace], capture_output=True, text=True)
        return [int(pid) for pid in r.stdout.split()]

    @staticmethod
    def _signal(pid: int, sig: int) -> None:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass

    def down(self) -> None:
        """Kill what runs in the namespaces, then remove them (their links go with them).
        The tracking host's namespace goes too, whether or not this object made it."""
        hosts = [*self.hosts, *(["mlflow"] if "mlflow" not in self.hosts else [])]
        for host in hosts:
            self.kill_host(host, signal.SIGTERM)
        time.sleep(1)
        for host in hosts:
            self.kill_host(host)
        for pid in self._pids_in(self._switch()):  # the links' relays, after the hosts' processes
            self._signal(pid, signal.SIGKILL)
        for p in self.procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        for ns in [self.ns(h) for h in hosts] + [self._switch()]:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for host in hosts:
            self._delay_file(host).unlink(missing_ok=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--name", default="grv")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--gpus", type=int, default=8)
    p.add_argument("--tracking", action="store_true", help="also a host 'mlflow': PostgreSQL and an MLflow server")
    p.add_argument("--relay", action="append", default=[], metavar="HOST",
                   help="this host's link through link_delay.py, so `slow` can delay it without netem")
    p.add_argument("action", choices=("up", "down", "exec", "cut", "mend", "slow", "status"))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="HOST [-- CMD ...] | HOST DELAY_MS [RATE]")
    args = p.parse_args(argv)
    c = NetnsCluster(args.name, args.workers, args.gpus, tracking=args.tracking, relayed=tuple(args.relay))
    if args.action == "up":
        why = NetnsCluster.available()
        if why:
            print(f"netns_cluster: {why}", file=sys.stderr)
            return 1
        up = {"up": c.up(), "head": c.head_address, "dashboard": c.dashboard_url, "token": str(c.token)}
        if args.tracking:
            up["tracking_uri"] = c.start_tracking()
        print(json.dumps(up))
    elif args.action == "down":
        c.down()
    elif args.action == "status":
        print(json.dumps(c.resources()))
    elif args.action == "exec":
        host, cmd = args.rest[0], args.rest[1:]
        cmd = cmd[1:] if cmd[:1] == ["--"] else cmd
        return subprocess.call(["ip", "netns", "exec", c.ns(host), *cmd], env=c.env())
    elif args.action == "slow":
        try:
            c.slow(args.rest[0], float(args.rest[1]), args.rest[2] if len(args.rest) > 2 else "1gbit")
        except (RuntimeError, ValueError) as e:  # no netem here, or a rate tc cannot read
            print(f"netns_cluster: {e}", file=sys.stderr)
            return 1
    else:
        getattr(c, args.action)(args.rest[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
