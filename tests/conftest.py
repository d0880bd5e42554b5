"""Shared test setup: a persistent JAX compilation cache, so reruns skip XLA compiles.

``JAX_COMPILATION_CACHE_DIR`` wins when set; otherwise the cache lives under the
repository's (git-ignored) ``.pytest_cache``.
"""

import os
import shutil
import tempfile
from pathlib import Path

import jax
import pytest
from hypothesis import settings

if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    jax.config.update(
        "jax_compilation_cache_dir", str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax")
    )
# Cache even quick compiles: tests compile many small functions.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)

# Property tests draw the same examples on every run, so the suite passes or fails the
# same way on every clone (a random draw once found an edge in CI's third run in a row).
# Explore new examples with `pytest --hypothesis-profile explore`.
settings.register_profile("default", derandomize=True, database=None)
settings.register_profile("explore", max_examples=1000, derandomize=False)
settings.load_profile("default")


@pytest.fixture(scope="session")
def ray_cluster():
    """The one real local Ray cluster of the test session, started by the first test
    that needs it."""
    from services.runtime.cluster import loopback_ray

    loopback_ray()
    import ray

    # Short path: Ray's unix sockets live under it (a 107-byte limit).
    temp_dir = tempfile.mkdtemp(prefix="groove-ray-", dir="/tmp")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=temp_dir, log_to_driver=False,
             _node_ip_address="127.0.0.1")  # loopback only: tests send no traffic to another address
    try:
        yield ray
    finally:
        ray.shutdown()
        shutil.rmtree(temp_dir, ignore_errors=True)
