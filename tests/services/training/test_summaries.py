"""The Ray engine's gradient step on its learners' summaries: the mean over every row,
whatever the split (per learner, or a node's learners added first), and a skipped step
when no learner answered."""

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


def _apply_flat(eta, learners: list[dict]):
    """`apply_summaries` as the coordinator applies learners that each sent their gradient."""
    parts = [summaries.split(s) for s in learners]
    return summaries.apply_summaries(_apply, eta, None, [p for _, p in parts], [s for s, _ in parts])


def test_the_step_is_the_mean_over_every_row_however_they_are_split():
    rows = np.random.default_rng(0).normal(size=(6, 3))
    eta = {"w": np.zeros(3)}
    split = _apply_flat(eta, [_summary(rows[:1]), _summary(rows[1:])])
    whole = _apply_flat(eta, [_summary(rows)])
    np.testing.assert_allclose(split[0]["w"], -rows.mean(0), rtol=1e-12)
    np.testing.assert_allclose(split[0]["w"], whole[0]["w"], rtol=1e-12)
    assert bool(split[2]) and split[3]["meta/skipped"] == 0
    assert split[3]["meta/loss"] == whole[3]["meta/loss"] == float(rows[:, 0].mean())


def test_no_learner_left_applies_nothing_and_counts_as_skipped():
    eta = {"w": np.ones(3)}
    got_eta, opt_state, finite, metrics = summaries.apply_summaries(_apply, eta, "opt", [], [])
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
    kept, parts = zip(*(summaries.split(a) for a in answers))
    got = summaries.traffic(4112, list(parts), list(kept), gather_s=0.25)
    # each answer: the gradient, 3 metrics floats, and the three scalars (8 bytes each as numpy)
    assert got == {"coordinator/eta_bytes_sent": 4112, "coordinator/bytes_received": 2 * (4112 + 12 + 3 * 8),
                   "coordinator/gradients_received": 2, "time/gather_s": 0.25}
    # The two added on their node first: one gradient's bytes, the rest as before.
    kept, part = summaries.reduce(answers)
    got = summaries.traffic(4112, [part], kept, gather_s=0.25)
    assert got["coordinator/bytes_received"] == 4112 + 2 * (12 + 3 * 8) and got["coordinator/gradients_received"] == 1


def _learners(seed: int, sizes) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for n in sizes:
        s = _summary(rng.normal(size=(n, 3)).astype(np.float32))
        s["grad"] = {"w": s["grad"]["w"].astype(np.float32)}  # a learner's summed gradient, in float32
        out.append(s)
    return out


def test_learners_added_on_their_node_first_give_the_flat_mean():
    """Two servers of four learners each, with unequal rows: the gradients added per node,
    then across nodes, are allclose to every learner's gradient added at the coordinator."""
    eta = {"w": np.zeros(3, np.float32)}
    learners = _learners(1, (3, 1, 4, 2, 5, 2, 1, 6))
    flat = _apply_flat(eta, learners)
    kept_a, part_a = summaries.reduce(learners[:4])
    kept_b, part_b = summaries.reduce(learners[4:])
    nodes = summaries.apply_summaries(_apply, eta, None, [part_a, part_b], kept_a + kept_b)
    assert part_a[1] + part_b[1] == 24 and part_a[0]["w"].dtype == np.float32
    np.testing.assert_allclose(nodes[0]["w"], flat[0]["w"], rtol=1e-6)
    assert nodes[3]["meta/loss"] == flat[3]["meta/loss"]


def test_a_learner_lost_on_a_node_leaves_the_mean_of_the_rows_that_answered():
    """A lost learner (None) in a node's group adds neither gradient nor rows: the step is
    the mean over the survivors' rows, as the coordinator would have made it without it."""
    eta = {"w": np.zeros(3, np.float32)}
    learners = _learners(2, (3, 4, 2, 5))
    kept, part = summaries.reduce([learners[0], None, learners[2], learners[3]])
    assert kept[1] is None and part[1] == 3 + 2 + 5
    got = summaries.apply_summaries(_apply, eta, None, [part], [k for k in kept if k is not None])
    want = _apply_flat(eta, [learners[0], learners[2], learners[3]])
    np.testing.assert_allclose(got[0]["w"], want[0]["w"], rtol=1e-6)
    assert summaries.reduce([None, None]) == ([None, None], None)
