"""A2C baselines (the normalisers of meta-test scores), computed once and kept on disk.

A baseline does not depend on η, so the returns of A2C on an environment at a budget are
trained once and reused by every later meta-test of any checkpoint. Entries live under
``<groove home>/baselines/<suite>/<env>-<digest>.json``; the digest covers everything
the returns are a function of: the environment's parameters (a Grid-World level's
arrays, a MinAtar game and its params), the budget, A2C's settings and this cache's
format version. Each file holds one record per A2C seed, so asking for more seeds later
trains only the new ones.

Writes replace the file atomically under an advisory lock, so concurrent meta-tests
never see a torn file and never drop each other's seeds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
from pathlib import Path

import jax
import numpy as np

from services.runtime import paths

# 2: A2C with separate, separately clipped actor and critic networks and a plain-MSE critic.
CACHE_VERSION = 2


@dataclasses.dataclass(frozen=True)
class BaselineKey:
    suite: str
    env: str
    digest: str
    describe: dict  # what the digest covers, written next to the records for a reader


def _digest_arrays(tree, h) -> None:
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())


def baseline_key(suite: str, env: str, budget, updates: int, rule, env_params=None, env_repr: str = "") -> BaselineKey:
    """The key of A2C (``rule``) trained ``updates`` updates on ``env`` of ``suite`` with
    ``budget``'s width; ``env_params`` (e.g. the level) enter the digest by value,
    ``env_repr`` (the environment object's settings) by text."""
    describe = {
        "version": CACHE_VERSION,
        "suite": suite,
        "env": env,
        "env_repr": env_repr,
        "updates": int(updates),
        "num_envs": budget.num_envs,
        "rollout_len": budget.rollout_len,
        "eval_episodes": budget.eval_episodes,
        "rule": repr(rule),
    }
    h = hashlib.blake2b(json.dumps(describe, sort_keys=True).encode(), digest_size=16)
    if env_params is not None:
        _digest_arrays(env_params, h)
    return BaselineKey(suite, env, h.hexdigest(), describe)


class BaselineCache:
    def __init__(self, root: str | Path | None = None):
        self.root = Path(root) if root is not None else paths.groove_home() / "baselines"

    def path(self, key: BaselineKey) -> Path:
        return self.root / key.suite / f"{key.env}-{key.digest}.json"

    def lookup(self, key: BaselineKey, seeds) -> dict[int, dict]:
        """The cached records of ``seeds`` that exist (seed -> record)."""
        data = self._read(self.path(key))
        return {s: data[str(s)] for s in seeds if str(s) in data}

    def store(self, key: BaselineKey, records: dict[int, dict]) -> None:
        """Add ``records`` (seed -> {"return", "random_return", "curve"}) to the entry."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        with _locked(path.with_suffix(".lock")):
            data = self._read(path)
            data.update({str(s): _plain(r) for s, r in records.items()})
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps({"describe": key.describe, "seeds": data}, indent=1))
            os.replace(tmp, path)

    @staticmethod
    def _read(path: Path) -> dict:
        try:
            return json.loads(path.read_text()).get("seeds", {})
        except (OSError, ValueError, AttributeError):
            return {}  # absent or unreadable: recompute (and rewrite) it


@contextlib.contextmanager
def _locked(lock: Path):
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _plain(record: dict) -> dict:
    def conv(v):
        a = np.asarray(v, np.float64)
        if a.ndim == 0:
            return float(a) if np.isfinite(a) else None
        return [float(x) if np.isfinite(x) else None for x in a.ravel()]

    return {k: conv(v) for k, v in record.items()}


def as_array(values) -> np.ndarray:
    """A JSON list (None for NaN) back as float64."""
    return np.asarray([np.nan if v is None else v for v in np.atleast_1d(values)], np.float64)
