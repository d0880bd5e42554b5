#!/usr/bin/env bash
# The paper shape on a GPU machine, in one prepared run; one JSON line per figure.
#
#   benchmarks/device_check.sh            # on the device: the paper preset's shapes
#   benchmarks/device_check.sh --dry-run  # anywhere: every step at tiny shapes (a test runs it on CPU)
#
# The device machine (the `device` tool's KINDS.md) has no network and its own image:
# Python 3.12 with JAX 0.11.2 (CUDA 13), flax, optax, chex, orbax, scipy, matplotlib,
# pyyaml and tqdm, but no Ray, MLflow, gymnax, gymnasium or rliable. So nothing is
# installed: the script runs the checkout's `groove_core` (and the presets of
# `services/config/__init__.py`, which need only pyyaml) from PYTHONPATH, on the image's JAX.
# Nothing it runs imports the packages the image lacks (`tests/benchmarks/test_device_check.py`
# runs the dry run with them blocked).
#
# Figures (benchmarks/paper_step.py, meta_memory.py, env_throughput.py):
#   1. the paper preset's meta-step, 512 lifetimes x 64 envs, LSTM 256 (and GRU 256),
#      lifetime minibatch 32 with remat, uniform scoring: compile, s/step, LPG
#      transitions/s, the device's peak memory and XLA's estimate of the same function;
#   2. XLA's memory estimate of the meta-gradient (meta_memory.py) at the preset's own
#      table size (gridworld_for), to set against the measured peak;
#   3. Grid-World env-steps/s and the antagonist A2C's seconds per level.
# Budget: under 8 minutes on an H100 (compiles dominate; the persistent compilation
# cache under $OUT is reused by later steps).
set -euo pipefail
cd "$(dirname "$0")/.."

dry=0
if [[ "${1:-}" == "--dry-run" ]]; then dry=1; elif [[ $# -gt 0 ]]; then
    echo "usage: benchmarks/device_check.sh [--dry-run]" >&2; exit 2
fi
out="${OUT:-$(mktemp -d)}"
mkdir -p "$out"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-$out/jax_cache}"
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # so memory_stats' peak is what the step used
py="${PYTHON:-python3}"

# Where the figures came from: the JAX version and the devices it sees.
"$py" -c 'import json, jax; print(json.dumps({"figure": "devices", "value": [d.device_kind for d in jax.devices()], "unit": "", "config": {"jax": jax.__version__, "backend": jax.default_backend()}}))'

if [[ $dry == 1 ]]; then
    "$py" benchmarks/paper_step.py --preset smoke --steps 2
    "$py" benchmarks/paper_step.py --preset smoke --steps 1 --no-halves -o lpg.cell=gru
    "$py" benchmarks/meta_memory.py --preset tiny --table preset --variant 2:remat
    "$py" benchmarks/env_throughput.py --levels 4 --envs 4 --steps 10 --antagonist-levels 2 --updates 10
else
    "$py" benchmarks/paper_step.py --preset paper --steps 3
    "$py" benchmarks/paper_step.py --preset paper --steps 3 --no-halves -o lpg.cell=gru
    "$py" benchmarks/meta_memory.py --preset paper --table preset --variant 32:remat
    "$py" benchmarks/env_throughput.py --levels 512 --envs 64 --steps 200 --antagonist-levels 64 --updates 2500
fi
