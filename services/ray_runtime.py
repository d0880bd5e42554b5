"""What every Ray actor process of a run shares with its driver."""

from __future__ import annotations

import os

import jax


def actor_env() -> dict:
    """Environment of actor processes: the same persistent compile cache as the driver."""
    env = {}
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    return env
