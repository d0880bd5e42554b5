"""What the Ray engine makes of its learners' summaries: one optimiser step on their
gradients, and the step's gradient and timing metrics.

A learner's summary is ``{"grad", "count", "metrics", "ended", "seconds"}``: its rows'
summed meta-gradient, how many rows it summed, their per-row metrics, whether any row
ended, and the seconds its jitted phase took.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from groove_core import step_metrics
from groove_core.phases import sum_gradients
from services.training.engine import StepClock


def apply_summaries(apply, eta, opt_state, summaries: list[dict]):
    """``(η, optimiser state, finite, metrics)`` after one optimiser step (``apply``, the
    jitted `MetaTrainer.apply_gradient`) on the surviving learners' summed gradients:
    added in float64, then divided by their count. With no learner left nothing is
    applied and the step counts as skipped."""
    if not summaries:
        return eta, opt_state, jnp.bool_(False), {"meta/skipped": 1}
    count = sum(s["count"] for s in summaries)
    grad = sum_gradients([s["grad"] for s in summaries])
    eta, opt_state, grad_norm, finite = apply(eta, opt_state, grad, count)
    metrics = jax.tree.map(lambda *m: np.concatenate(m), *[s["metrics"] for s in summaries])
    return eta, opt_state, finite, step_metrics.gradient(metrics, grad_norm, finite)


def nbytes(tree) -> int:
    """Bytes of the arrays in ``tree`` (what crosses the network for it, less framing)."""
    return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(tree)))


def traffic(eta_bytes: int, summaries: list[dict], gather_s: float) -> dict:
    """The coordinator's traffic of one step: η put once into the object store (each node
    pulls one copy), the learners' summaries received, and the seconds spent gathering
    them (waiting for the slowest learner included)."""
    return {"coordinator/eta_bytes_sent": eta_bytes,
            "coordinator/bytes_received": sum(nbytes(s) for s in summaries),
            "time/gather_s": gather_s}


def timings(clock: StepClock, summaries: list[dict]) -> tuple[dict, dict]:
    """``(seconds of each phase, the step's time metrics)``. The coordinator's overhead is
    the share of the step not spent in the slowest learner's jitted phase."""
    jit = [s["seconds"] for s in summaries]
    phases = dict(clock.phases, step=clock.total, learner_max=max(jit, default=0.0),
                  learner_mean=float(np.mean(jit)) if jit else 0.0)
    return phases, {
        "time/learner_jit_s": phases["learner_max"],
        "time/step_s": clock.total,
        "time/coordinator_overhead": 1.0 - phases["learner_max"] / max(clock.total, 1e-12),
    }
