"""Which accelerators a process's JAX sees, said in a line and recorded as MLflow tags."""

from __future__ import annotations

from collections import Counter

import jax


def device_names() -> list[str]:
    """``platform:kind`` of every device this process's JAX sees, e.g. ``gpu:NVIDIA H100 80GB HBM3``."""
    return [f"{d.platform}:{d.device_kind}" for d in jax.devices()]


def summary(per_learner: list[list[str]]) -> str:
    """One line for the devices of each learner: ``2 learners × 1 cpu:cpu``, or, where they
    differ, each kind of learner in turn (``7 learners × 1 gpu:… ; 1 learner × 1 cpu:cpu``)."""
    kinds = Counter(tuple(sorted(Counter(names).items())) for names in per_learner)
    parts = []
    for devices, learners in kinds.items():
        what = " + ".join(f"{n} {name}" for name, n in devices) or "no devices"
        parts.append(f"{learners} learner{'s' if learners != 1 else ''} × {what}")
    return "; ".join(parts)
