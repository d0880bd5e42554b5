"""What several `groove` commands share: joining Ray, the JAX compilation cache, level names.

No command module imports another; what two of them need lives here (`tests/test_layout.py`).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import warnings
from pathlib import Path

from services import paths
from services.errors import RuntimeFailure, UsageError

SEED_LIMIT = 2**32  # PRNGKey seeds are 32-bit here (x64 off)


def setup_jax_cache() -> None:
    """The persistent compilation cache under the groove home, unless one is set."""
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR") and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(paths.groove_home() / "jax_cache"))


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


def connect_ray(address: str | None) -> bool:
    """Connect to (or start) Ray; True when this call started it (so it shuts it down)."""
    import ray

    # Inside a `ray job submit` job the cluster's address arrives in RAY_ADDRESS.
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is not None:
        reachable(address)
    if ray.is_initialized():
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
                ray.init(address="local", include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
                         _node_ip_address="127.0.0.1")
            else:
                ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
    except ConnectionError as e:
        raise RuntimeFailure(f"Ray cluster at {address or 'local'} unreachable: {' '.join(str(e).split())}") from None
    except Exception as e:  # ray raises RuntimeError/ValueError for auth and version problems
        raise RuntimeFailure(f"could not start or join Ray ({address or 'local'}): {' '.join(str(e).split())[:300]}") from None
    _say_token_once()
    return True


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


def run_directory(ref: str, tracking_uri: str | None, flag: str) -> Path:
    """A run's checkpoint directory from ``ref``: the directory itself, a run id under the
    groove home, or a run id whose checkpoints live elsewhere (``--checkpoint-dir``), which
    its MLflow tag says."""
    from services import checkpoints

    try:
        return checkpoints.find_checkpoint_dir(ref, paths.checkpoint_root(), flag)
    except RuntimeFailure:
        if not looks_like_run_id(ref):
            raise
    from services import tracking

    client = tracking.connect(tracking_uri or paths.default_tracking_uri())
    try:
        tag = client.get_run(ref).data.tags.get("groove.checkpoint_dir")
    except Exception:
        tag = None
    if tag and Path(tag).is_dir():
        return Path(tag)
    raise RuntimeFailure(f"{flag} {ref}: no checkpoints found for this run")


def looks_like_run_id(ref: str) -> bool:
    return len(ref) == 32 and all(c in "0123456789abcdef" for c in ref)


def register_run(registrar, ckpt_dir: Path) -> list[tuple[str, str]]:
    """Register a run's best and last η (`services.registry.RunRegistrar`); ``[(alias, version)]``.
    What `groove train` does at the end of a run, and `groove sync` when the store was away then."""
    from services import metatest

    done = []
    for alias in ("best", "last"):
        src = metatest.load_checkpoint(ckpt_dir, "latest" if alias == "last" else alias)
        done.append((alias, registrar.register(alias, src.step, src.rule, src.eta, {"method": src.method})))
    return done


def resolve_level(name: str, seed: int | None):
    """``(level, seed)`` for a command-line level name; UsageError for anything else."""
    from groove_core.envs.levels import HANDCRAFTED_SPECS, parse_level

    if name.startswith("random:"):
        text = name.split(":", 1)[1]
        try:
            own = int(text)
        except ValueError:
            raise UsageError(f"bad level {name!r}: expected random:SEED with an integer SEED") from None
        if seed is not None and seed != own:
            raise UsageError(f"level {name!r} carries its seed; --seed {seed} contradicts it")
        seed = own
    elif name != "random" and name not in HANDCRAFTED_SPECS:
        choices = ", ".join([*HANDCRAFTED_SPECS, "random", "random:SEED"])
        raise UsageError(f"unknown level {name!r}; choose from {choices}")
    seed = 0 if seed is None else seed
    if not 0 <= seed < SEED_LIMIT:
        raise UsageError(f"seed {seed} out of range: expected 0 <= seed < {SEED_LIMIT}")
    try:
        return parse_level(name, seed), seed
    except ValueError as e:
        raise UsageError(str(e)) from None


