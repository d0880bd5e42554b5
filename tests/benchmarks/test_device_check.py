"""`benchmarks/device_check.sh --dry-run`: every step of the device script at tiny shapes,
on CPU, with the packages the device image lacks (Ray, MLflow, gymnax, gymnasium,
rliable, ale-py, MinAtar) made unimportable — so what runs there needs none of them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MISSING_ON_DEVICE = ("ray", "mlflow", "gymnax", "gymnasium", "rliable", "ale_py", "minatar")


@pytest.mark.slow  # 219 s on a 2-core machine like CI's (four cold processes); run it before spending device time
def test_dry_run_runs_every_step_without_the_missing_packages(tmp_path):
    block = tmp_path / "block"
    block.mkdir()
    (block / "sitecustomize.py").write_text(
        "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in MISSING_ON_DEVICE)
    )
    env = {**os.environ, "PYTHON": sys.executable, "OUT": str(tmp_path / "out"), "PYTHONPATH": str(block),
           "JAX_COMPILATION_CACHE_DIR": str(ROOT / ".pytest_cache" / "jax"), "JAX_PLATFORMS": "cpu",
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}  # a rerun loads every compile
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--dry-run"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    figures = {r.get("figure") or r.get("bench") for r in rows}
    assert {"devices", "init_s", "advance_compile_s", "xla_peak_estimate_gib", "first_step_s", "meta_step_s",
            "lpg_transitions_per_s", "halves_max_rel_err", "peak_rss_gib", "meta_memory",
            "gridworld_env_steps_per_s", "a2c_seconds_per_level"} <= figures, figures
    halves = next(r for r in rows if r.get("figure") == "halves_max_rel_err")
    assert halves["config"]["halves_allclose"] and halves["value"] < 1e-4
    cells = {r["config"]["cell"] for r in rows if r.get("figure") == "first_step_s"}
    assert cells == {"lstm16", "gru16"}
    memory = next(r for r in rows if r.get("bench") == "meta_memory")
    assert memory["table"] == "5x5x2^5"  # the smoke preset's own table, not the padded one
    assert all(r["value"] > 0 for r in rows if r.get("figure") in ("meta_step_s", "lpg_transitions_per_s"))
