"""The Ray engine's gradient step on its learners' summaries: the mean over every row,
whatever the split, and a skipped step when no learner answered."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from services.training import summaries
from services.training.engine import StepClock


def _apply(eta, opt_state, grad_sum, count):  # the shape of `MetaTrainer.apply_gradient`, plain SGD
    grad = jax.tree.map(lambda g: g / count, grad_sum)
    norm = optax.global_norm(grad)
    return jax.tree.map(lambda e, g: e - g, eta, grad), opt_state, norm, jnp.isfinite(norm)


def _summary(rows: np.ndarray) -> dict:
    n = len(rows)
    return {"grad": {"w": rows.sum(0)}, "count": n, "ended": False, "seconds": float(n),
            "metrics": {"meta_objective": -rows[:, 0], "rollout_return": rows[:, 0], "episodes": np.ones(n),
                        "policy_entropy": np.zeros(n), "critic_loss": np.zeros(n)}}


def test_the_step_is_the_mean_over_every_row_however_they_are_split():
    rows = np.random.default_rng(0).normal(size=(6, 3))
    eta = {"w": np.zeros(3)}
    split = summaries.apply_summaries(_apply, eta, None, [_summary(rows[:1]), _summary(rows[1:])])
    whole = summaries.apply_summaries(_apply, eta, None, [_summary(rows)])
    np.testing.assert_allclose(split[0]["w"], -rows.mean(0), rtol=1e-12)
    np.testing.assert_allclose(split[0]["w"], whole[0]["w"], rtol=1e-12)
    assert bool(split[2]) and split[3]["meta/skipped"] == 0
    assert split[3]["meta/loss"] == whole[3]["meta/loss"] == float(rows[:, 0].mean())


def test_no_learner_left_applies_nothing_and_counts_as_skipped():
    eta = {"w": np.ones(3)}
    got_eta, opt_state, finite, metrics = summaries.apply_summaries(_apply, eta, "opt", [])
    assert got_eta is eta and opt_state == "opt" and not bool(finite) and metrics == {"meta/skipped": 1}


def test_overhead_is_the_share_of_the_step_outside_the_slowest_learner():
    clock = StepClock()
    clock.tick("dispatch")
    phases, metrics = summaries.timings(clock, [{"seconds": 0.0}, {"seconds": 0.0}])
    assert phases["learner_max"] == 0.0 and metrics["time/coordinator_overhead"] == 1.0
    phases, metrics = summaries.timings(clock, [{"seconds": 1e6}, {"seconds": 2e6}])
    assert phases["learner_mean"] == 1.5e6 and metrics["time/learner_jit_s"] == 2e6
    assert metrics["time/coordinator_overhead"] < 0


def test_traffic_counts_the_bytes_of_what_was_received():
    grad = {"w": np.zeros((256, 4), np.float32), "b": np.zeros(4, np.float32)}  # 4112 bytes
    answers = [{"grad": grad, "count": 3, "metrics": {"x": np.zeros(3, np.float32)}, "ended": 0, "seconds": 0.5}] * 2
    assert summaries.nbytes(grad) == 4112
    got = summaries.traffic(4112, answers, gather_s=0.25)
    # each answer: the gradient, 3 metrics floats, and the three scalars (8 bytes each as numpy)
    assert got == {"coordinator/eta_bytes_sent": 4112, "coordinator/bytes_received": 2 * (4112 + 12 + 3 * 8),
                   "time/gather_s": 0.25}
