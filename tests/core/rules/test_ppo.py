"""PPO: shapes, the minibatch shuffle's key, equivalence to A2C in the one-step limit,
learning a small level (default suite) and Sparse at a real lifetime (slow)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.envs.levels import handcrafted_level
from groove_core.envs.optimal import optimal_return
from groove_core.evaluation.train import make_train, make_train_batch
from groove_core.rules.a2c import A2C
from groove_core.rules.optim import NetworkOptimizer
from groove_core.rules.ppo import PPO
from groove_core.rules import optim

from tiny_levels import corner_level, dense_rollout

ENV = GridWorld("tabular")
AGENT = make_agent("tabular", ENV)


@pytest.fixture(scope="module")
def setup():
    return dense_rollout(ENV, AGENT, noise=0.1)


def _update(rule, params, rollout, key):
    return jax.jit(lambda k, p, r: optim.update(rule, k, AGENT, p, optim.init_state(rule, p), r))(key, params, rollout)


def test_update_keeps_shapes_and_is_finite(setup):
    params, rollout = setup
    new, _, metrics = _update(PPO(num_minibatches=4), params, rollout, jax.random.PRNGKey(0))
    assert jax.tree.structure(new) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(params)):
        assert a.shape == b.shape and bool(jnp.all(jnp.isfinite(a)))
    # The loss's figures, and each network's gradient norm from the one optimiser step.
    assert set(metrics) == {"loss", "pg_loss", "value_loss", "entropy", "clip_frac",
                            "grad_norm_policy", "grad_norm_y", "grad_norm_value"}
    assert all(m.shape == () and bool(jnp.isfinite(m)) for m in metrics.values())
    assert not np.allclose(new["params"]["policy"], params["params"]["policy"])
    np.testing.assert_array_equal(new["params"]["y"], params["params"]["y"])


def test_minibatch_order_comes_from_the_key(setup):
    params, rollout = setup
    rule = PPO(num_minibatches=4)
    a, _, _ = _update(rule, params, rollout, jax.random.PRNGKey(0))
    b, _, _ = _update(rule, params, rollout, jax.random.PRNGKey(0))
    c, _, _ = _update(rule, params, rollout, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a["params"]["policy"], b["params"]["policy"])
    assert not np.allclose(a["params"]["policy"], c["params"]["policy"])


def test_one_epoch_one_minibatch_is_a2c(setup):
    # At the behaviour policy the ratio is 1, so the clipped surrogate's gradient is the
    # policy gradient: one full-batch step of PPO is one A2C step.
    params, rollout = setup
    opt = NetworkOptimizer(policy_lr=40.0, value_lr=4.0)
    ppo, _, _ = _update(PPO(num_epochs=1, num_minibatches=1, opt=opt), params, rollout, jax.random.PRNGKey(0))
    a2c, _, _ = _update(A2C(opt=opt), params, rollout, jax.random.PRNGKey(0))
    for x, y in zip(jax.tree.leaves(ppo), jax.tree.leaves(a2c)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_indivisible_minibatches_are_refused(setup):
    params, rollout = setup  # 6 × 8 = 48 transitions
    with pytest.raises(ValueError, match="minibatches"):
        _update(PPO(num_minibatches=5), params, rollout, jax.random.PRNGKey(0))


def test_ppo_learns_a_small_level():
    level = corner_level()
    res = make_train(ENV, AGENT, PPO(), 40, num_envs=16, num_eval_episodes=64)(jax.random.PRNGKey(0), level)
    assert float(res.random_return) < 0.2
    assert float(res.final_return) >= 0.9


@pytest.mark.slow
def test_ppo_learns_sparse():
    level = handcrafted_level("sparse", 0)
    seeds = 3
    levels = jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds,) + x.shape), level)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(seeds)])
    res = make_train_batch(ENV, AGENT, PPO(), 500, num_eval_episodes=128)(keys, levels)
    opt = float(optimal_return(level))
    assert np.all(np.asarray(res.final_return) >= 0.9 * opt), res.final_return
    assert float(np.mean(res.random_return)) < 0.5 * opt


def test_ppo_update_raises_the_return_of_a_bandit():
    """Fails if the update's sign is flipped (the same bandit as A2C's test)."""
    from bandit import bandit_return

    assert bandit_return(PPO(opt=NetworkOptimizer(policy_lr=0.3, value_lr=0.3))) > 0.8
    assert bandit_return(PPO(opt=NetworkOptimizer(policy_lr=-0.3, value_lr=0.3))) < 0.1
