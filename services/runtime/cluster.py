"""Joining Ray: the reachability check, the loopback-only embedded cluster, the token line,
and what every actor process of a run shares with its driver.

Ray and JAX are imported in the functions that start them: `groove train` imports this
module at start-up, so a refused argument stays quick, and Ray must be imported only after
`loopback_ray` has set the environment its servers read."""

from __future__ import annotations

import logging
import os
import socket
import sys
import warnings
from pathlib import Path

from services.runtime.errors import RuntimeFailure, UsageError, one_line


def actor_env() -> dict:
    """Environment of actor processes: the same persistent compile cache as the driver."""
    import jax

    env = {}
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    return env


def reachable(address: str, timeout: float = 5.0) -> None:
    """Refuse an address nothing listens on: Ray itself would retry for minutes."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    default_port = 10001 if address.startswith("ray://") else 6379
    host, _, port = hostport.rpartition(":") if ":" in hostport else (hostport, "", str(default_port))
    try:
        port_n = int(port)
    except ValueError:
        raise UsageError(f"--address {address}: expected HOST:PORT, auto or ray://HOST:PORT") from None
    try:
        with socket.create_connection((host.strip("[]"), port_n), timeout=timeout):
            pass
    except OSError as e:
        raise RuntimeFailure(f"Ray cluster at {address} unreachable: {e.strerror or e}") from None


def loopback_ray() -> None:
    """Make a Ray cluster this process starts a loopback one: its node address 127.0.0.1, so
    every Ray server binds there and no traffic leaves the machine. Ray 2.60's `ray.init`
    swaps 127.0.0.1 for the machine's routable address unless its single-machine mode is
    on (`RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`, read when ray is imported; the module
    constant too, for a ray imported already). Pass ``_node_ip_address="127.0.0.1"`` to
    `ray.init` as well."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


def connect_ray(address: str | None, dashboard: bool = False) -> bool:
    """Connect to (or start) Ray; True when this call started it (so it shuts it down).
    ``dashboard``: an embedded cluster starts Ray's dashboard on 127.0.0.1 and says its URL
    (a cluster joined has its own)."""
    import ray

    # Inside a `ray job submit` job the cluster's address arrives in RAY_ADDRESS.
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is not None:
        reachable(address)
    if ray.is_initialized():
        _condense_node_messages()
        return False  # e.g. a test session's cluster, or a caller that set one up
    if address is None:
        loopback_ray()
    try:
        with warnings.catch_warnings():
            # Ray starts its processes with fork+exec (subprocess), which JAX's at-fork hook
            # warns about; nothing runs between the fork and the exec, so nothing can deadlock.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            # Ray's own INFO/WARNING lines (the banner, the token notice) give way to the one below.
            if address is None:
                # The embedded cluster is this process's alone: loopback only, never the network.
                ctx = ray.init(address="local", include_dashboard=dashboard, dashboard_host="127.0.0.1",
                               log_to_driver=False, logging_level=logging.ERROR, _node_ip_address="127.0.0.1")
                if dashboard:
                    print(f"groove: Ray dashboard of this run at http://{ctx.dashboard_url} "
                          "(sign in with the cluster token)", flush=True)
            else:
                ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
    except ConnectionError as e:
        raise RuntimeFailure(f"Ray cluster at {address or 'local'} unreachable: {one_line(e)}") from None
    except Exception as e:  # ray raises RuntimeError/ValueError for auth and version problems
        raise RuntimeFailure(f"could not start or join Ray ({address or 'local'}): {one_line(e, 300)}") from None
    _say_token_once()
    _condense_node_messages()
    return True


def _condense_node_messages() -> None:
    """Ray's forwarded node messages (a node marked dead, a raylet's stack dump) as one line
    each (`ray_messages`)."""
    import ray._private.worker as worker

    from services.runtime import ray_messages

    node = getattr(worker, "_global_node", None)
    try:
        log_dir = node.get_logs_dir_path() if node is not None else None
    except Exception:
        log_dir = None
    if not ray_messages.install(lambda m: print(m, flush=True), log_dir):
        print("groove: this Ray has no print_to_stdstream to wrap; its node messages reach the output as Ray "
              "writes them", flush=True)


_TOKEN_SAID: list[bool] = []


def _say_token_once() -> None:
    """Where the cluster's token lives, once per process, in one line (Ray 2.60 turns token
    authentication on by default; `docs/cluster.md` says how clients use it)."""
    if _TOKEN_SAID or os.environ.get("RAY_AUTH_MODE", "").lower() != "token":
        return
    _TOKEN_SAID.append(True)
    token = os.environ.get("RAY_AUTH_TOKEN_PATH") or str(Path.home() / ".ray" / "auth_token")
    if os.environ.get("RAY_AUTH_TOKEN"):
        token = "$RAY_AUTH_TOKEN"
    print(f"groove: Ray token authentication is on; the cluster token is in {token}", file=sys.stderr, flush=True)
