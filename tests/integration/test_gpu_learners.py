"""GPU learners as Ray schedules them, on a cluster that declares GPUs it does not have.

CI has no GPU, so the GPUs here are Ray's logical resources (``num_gpus=2``) and
JAX, which has no CUDA backend installed, computes on the CPU. What this checks is the
part that is ours: that `groove train`'s path picks GPU learners on a GPU cluster, that
each learner holds its own GPU (Ray sets ``CUDA_VISIBLE_DEVICES`` per learner), that the
buffer and scorer still fit on the CPUs beside them, and that a meta-step runs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import jax

REPO = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from services.runtime.cluster import loopback_ray
    loopback_ray()  # every server of this cluster on 127.0.0.1
    import ray
    from groove_core.metatrain import trainer_for
    from services.config import job as config
    from services.training.ray_engine import RayEngine

    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, _temp_dir=sys.argv[1], log_to_driver=False,
             _node_ip_address="127.0.0.1")
    job = config.resolve("smoke", overrides=["lifetimes_per_learner=2", "num_lifetimes=4"], flags={"num_learners": 2})
    use_gpu = config.check_cluster(job, ray.cluster_resources().get("GPU", 0))
    engine = RayEngine(job, use_gpu)
    try:
        engine.start(trainer_for(job.global_core()).init())
        metrics = [engine.step() for _ in range(2)]
        out = {
            "use_gpu": use_gpu,
            "ray_learners": config.use_ray_learners(job, use_gpu),
            "accelerators": ray.get([lr.accelerators.remote() for lr in engine.workers.learners]),
            "loss": [m["meta/loss"] for m in metrics],
        }
    finally:
        engine.close()
        ray.shutdown()
    print("RESULT " + json.dumps(out))
    """
)


def test_gpu_learners_each_hold_a_gpu_and_step():
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}  # a cluster of its own
    env["JAX_PLATFORMS"] = "cpu"
    if jax.config.jax_compilation_cache_dir:
        env.setdefault("JAX_COMPILATION_CACHE_DIR", jax.config.jax_compilation_cache_dir)
    temp = tempfile.mkdtemp(prefix="groove-gpu-", dir="/tmp")  # short: Ray's socket paths
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, temp], capture_output=True, text=True, env=env, cwd=REPO, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("RESULT "))[len("RESULT "):])
    assert out["use_gpu"] and out["ray_learners"]
    held = [a["gpu_ids"] for a in out["accelerators"]]
    assert sorted(g for ids in held for g in ids) == ["0", "1"] and all(len(ids) == 1 for ids in held)
    assert [a["cuda_visible"] for a in out["accelerators"]] == [ids[0] for ids in held]
    assert all(isinstance(x, float) for x in out["loss"])
