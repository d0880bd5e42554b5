"""What the Ray engine makes of its learners' summaries: one optimiser step on their
gradients, and the step's gradient and timing metrics.

A learner's summary is ``{"grad", "count", "metrics", "ended", "seconds"}``: its rows'
summed meta-gradient, how many rows it summed, their per-row metrics, whether any row
ended, and the seconds its jitted phase took. The learners on one node may have their
gradients added there first (`reduce`), so what the coordinator applies is a list of
``(gradient, rows)`` parts beside the summaries without their gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from groove_core import step_metrics
from groove_core.phases import sum_gradients
from services.training.engine import StepClock


def apply_summaries(apply, eta, opt_state, parts: list[tuple], summaries: list[dict]):
    """``(η, optimiser state, finite, metrics)`` after one optimiser step (``apply``, the
    jitted `MetaTrainer.apply_gradient`) on the surviving learners' gradients, ``parts``:
    ``(summed gradient, rows)`` of one learner or of a node's learners added (`reduce`),
    added in float64, then divided by their rows. ``summaries``: the surviving learners'
    summaries (their per-row metrics). With no learner left nothing is applied and the step
    counts as skipped."""
    if not parts:
        return eta, opt_state, jnp.bool_(False), {"meta/skipped": 1}
    count = sum(c for _, c in parts)
    grad = sum_gradients([g for g, _ in parts])
    eta, opt_state, grad_norm, finite = apply(eta, opt_state, grad, count)
    metrics = jax.tree.map(lambda *m: np.concatenate(m), *[s["metrics"] for s in summaries])
    return eta, opt_state, finite, step_metrics.gradient(metrics, grad_norm, finite)


def split(summary: dict) -> tuple[dict, tuple]:
    """A learner's summary as ``(the summary without its gradient, (gradient, rows))``."""
    return {k: v for k, v in summary.items() if k != "grad"}, (summary["grad"], summary["count"])


def reduce(summaries: list[dict | None]) -> tuple[list[dict | None], tuple | None]:
    """The summaries of the learners on one node (None: a learner lost) as ``(each without
    its gradient, (their gradients' sum, their rows))``, the sum None when none answered.
    The sum is in float64, returned in the gradient's dtype: one gradient's bytes for the
    node, and the same mean as the learners' gradients added one by one, to float rounding."""
    kept = [split(s) if s is not None else (None, None) for s in summaries]
    parts = [part for _, part in kept if part is not None]
    if not parts:
        return [s for s, _ in kept], None
    return [s for s, _ in kept], (sum_gradients([g for g, _ in parts]), sum(c for _, c in parts))


def nbytes(tree) -> int:
    """Bytes of the arrays in ``tree`` (what crosses the network for it, less framing)."""
    return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(tree)))


def traffic(eta_bytes: int, parts: list[tuple], summaries: list[dict], gather_s: float) -> dict:
    """The coordinator's traffic of one step: η put once into the object store (each node
    pulls one copy), the gradients and summaries received, and the seconds spent gathering
    them (waiting for the slowest learner included)."""
    received = sum(nbytes(g) for g, _ in parts) + sum(nbytes(s) for s in summaries)
    return {"coordinator/eta_bytes_sent": eta_bytes, "coordinator/bytes_received": received,
            "coordinator/gradients_received": len(parts), "time/gather_s": gather_s}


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
