"""The persistent JAX compilation cache every groove process (and its Ray actors) shares.

JAX is imported in `setup_jax_cache`, not here: `groove train` imports this module at
start-up, before it knows it will train (`benchmarks/cli_latency.py`)."""

from __future__ import annotations

import os

from services.runtime import paths


def setup_jax_cache() -> None:
    """The persistent compilation cache under the groove home, unless one is set."""
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR") and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(paths.groove_home() / "jax_cache"))
