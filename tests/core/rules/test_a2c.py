"""A2C: shapes and finiteness, the per-network optimiser (groups, step sizes, each
network's own clip), the direction of the update on a bandit,
learning on a small level, and (slow) the paper's 2500-update lifetime on the five
handcrafted levels against the uniform-random policy and the DP optimum."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.envs.levels import HANDCRAFTED_SPECS, LevelDistribution, handcrafted_level, sample_level, stack_levels
from groove_core.envs.optimal import optimal_return
from groove_core.evaluation.returns import agent_policy
from groove_core.evaluation.train import make_train, make_train_batch
from groove_core.rollout import collect, reset_envs
from groove_core.rules.a2c import A2C
from groove_core.rules.optim import NetworkOptimizer, param_groups
from groove_core.rules import optim

from bandit import bandit_return
from tiny_levels import corner_level

TAB = GridWorld("tabular")
start = optim.init_state  # a rule's optimiser state at the start of a lifetime
FEAT = GridWorld("features")


def rollout_for(env, agent, params, level, key, num_envs=8, length=6):
    k_env, k_roll = jax.random.split(key)
    state = reset_envs(k_env, env, level, num_envs)
    rollout, _ = collect(k_roll, env, agent_policy(agent, params), state, level, length)
    return rollout


@pytest.fixture(scope="module")
def tabular_setup():
    agent = make_agent("tabular", TAB)
    level = handcrafted_level("dense")
    params = agent.init(jax.random.PRNGKey(0), jnp.zeros((1,), jnp.int32))
    # A non-uniform starting policy so advantages and log-probs are not all alike.
    params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(jax.random.PRNGKey(1), p.shape), params)
    return agent, level, params, rollout_for(TAB, agent, params, level, jax.random.PRNGKey(2))


def test_param_groups_name_the_heads():
    tab = make_agent("tabular", TAB).init(jax.random.PRNGKey(0), jnp.zeros((1,), jnp.int32))
    assert param_groups(tab) == {"params": {"policy": "policy", "y": "y", "value": "value"}}
    mlp = make_agent("mlp", FEAT).init(jax.random.PRNGKey(0), jnp.zeros((1,) + FEAT.observation_shape))
    groups = param_groups(mlp)["params"]
    # Three separate networks, each with its own torso: every leaf is named by its network.
    assert set(groups) == {"policy", "y", "value"}
    for name in groups:
        assert set(jax.tree.leaves(groups[name])) == {name}
        assert set(groups[name]) == {"Dense_0", "Dense_1", "head"}


def test_update_keeps_shapes_and_is_finite(tabular_setup):
    agent, _, params, rollout = tabular_setup
    rule = A2C()
    new, opt_state, metrics = jax.jit(lambda p, o, r: optim.update(rule, jax.random.PRNGKey(0), agent, p, o, r))(
        params, optim.init_state(rule, params), rollout
    )
    assert jax.tree.structure(new) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(params)):
        assert a.shape == b.shape and a.dtype == b.dtype and bool(jnp.all(jnp.isfinite(a)))
    assert set(metrics) == {"loss", "pg_loss", "value_loss", "entropy", "grad_norm_policy", "grad_norm_y", "grad_norm_value"}
    assert all(m.shape == () and bool(jnp.isfinite(m)) for m in metrics.values())
    # A2C trains the actor and the critic, never LPG's y head.
    assert not np.allclose(new["params"]["policy"], params["params"]["policy"])
    assert not np.allclose(new["params"]["value"], params["params"]["value"])
    np.testing.assert_array_equal(new["params"]["y"], params["params"]["y"])


def test_networks_step_by_their_own_rates_after_their_own_clipping(tabular_setup):
    agent, _, params, rollout = tabular_setup
    grads, _ = jax.grad(A2C().loss, has_aux=True)(params, agent, rollout)
    norms = {h: float(optax.tree.norm(grads["params"][h])) for h in ("policy", "value")}
    assert norms["policy"] > 0 and norms["value"] > 0
    for max_norm in (None, min(norms.values()) / 3, 1e9):
        rule = A2C(opt=NetworkOptimizer(policy_lr=40.0, value_lr=4.0, max_grad_norm=max_norm))
        new, _, metrics = optim.update(rule, jax.random.PRNGKey(0), agent, params, start(rule, params), rollout)
        for head, lr in (("policy", 40.0), ("value", 4.0)):
            # Each network clipped by its own norm, not by the norm of all together.
            scale = 1.0 if max_norm is None else min(1.0, max_norm / norms[head])
            step = new["params"][head] - params["params"][head]
            np.testing.assert_allclose(step, -lr * scale * grads["params"][head], rtol=1e-4, atol=1e-7)
            assert float(metrics[f"grad_norm_{head}"]) == pytest.approx(norms[head], rel=1e-5)


def test_critic_loss_is_the_plain_mse_to_the_lambda_returns(tabular_setup):
    agent, _, params, rollout = tabular_setup
    from groove_core.rollout import gae

    out = agent.apply(params, rollout.obs)
    _, targets = gae(rollout.rewards, out.value, rollout.dones, 0.99, 0.95)
    _, metrics = A2C().loss(params, agent, rollout)
    assert float(metrics["value_loss"]) == pytest.approx(float(jnp.mean(jnp.square(targets - out.value[:-1]))), rel=1e-6)


def test_a2c_update_raises_the_return_of_a_bandit():
    """Fails if the update's sign is flipped: the paying arm's probability must rise from 0.2."""
    assert bandit_return(A2C(opt=NetworkOptimizer(policy_lr=1.0, value_lr=1.0))) > 0.8
    assert bandit_return(A2C(opt=NetworkOptimizer(policy_lr=-1.0, value_lr=1.0))) < 0.1  # the check can fail


def test_policy_gradient_raises_the_probability_of_advantageous_actions(tabular_setup):
    agent, _, params, rollout = tabular_setup
    rule = A2C(entropy_coef=0.0)
    out = agent.apply(params, rollout.obs)
    from groove_core.rollout import gae

    adv, _ = gae(rollout.rewards, out.value, rollout.dones, rule.gamma, rule.gae_lambda)
    new, _, _ = optim.update(rule, jax.random.PRNGKey(0), agent, params, start(rule, params), rollout)
    logp = lambda p: jnp.take_along_axis(  # noqa: E731
        jax.nn.log_softmax(agent.apply(p, rollout.obs[:-1]).logits), rollout.actions[..., None], -1
    )[..., 0]
    # The surrogate Σ adv·log π(a|s) must go up after one step.
    norm_adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    assert float(jnp.sum(norm_adv * logp(new))) > float(jnp.sum(norm_adv * logp(params)))


def test_mlp_agent_with_adam_updates_its_actor_and_critic_networks():
    agent = make_agent("mlp", FEAT)
    level = handcrafted_level("sparse")
    params = agent.init(jax.random.PRNGKey(0), jnp.zeros((1,) + FEAT.observation_shape))
    rollout = rollout_for(FEAT, agent, params, level, jax.random.PRNGKey(1))
    rule = A2C(opt=NetworkOptimizer("adam", policy_lr=5e-4, value_lr=5e-4))
    new, _, metrics = optim.update(rule, jax.random.PRNGKey(0), agent, params, start(rule, params), rollout)
    assert all(bool(jnp.isfinite(m)) for m in metrics.values())
    for name in ("policy", "value"):
        for layer in ("Dense_0", "head"):
            assert not np.allclose(new["params"][name][layer]["kernel"], params["params"][name][layer]["kernel"]), name
    for a, b in zip(jax.tree.leaves(new["params"]["y"]), jax.tree.leaves(params["params"]["y"])):
        np.testing.assert_array_equal(a, b)


def test_unknown_optimizer_is_refused():
    with pytest.raises(ValueError, match="unknown optimizer"):
        NetworkOptimizer("rmsprop")


def test_a2c_learns_a_small_level_quickly():
    level = corner_level()
    train = make_train(TAB, make_agent("tabular", TAB), A2C(), 40, num_envs=16, num_eval_episodes=64)
    res = train(jax.random.PRNGKey(0), level)
    assert float(optimal_return(level)) == pytest.approx(1.0)
    assert float(res.random_return) < 0.2
    assert float(res.final_return) >= 0.9


def test_a2c_stays_below_the_dp_optimum_on_random_levels():
    dist = LevelDistribution(max_size=6, max_steps_range=(20, 60))
    levels = jax.vmap(lambda k: sample_level(k, dist))(jax.random.split(jax.random.PRNGKey(11), 6))
    train = make_train_batch(TAB, make_agent("tabular", TAB), A2C(), 30, num_envs=16, num_eval_episodes=256)
    res = train(jax.random.split(jax.random.PRNGKey(0), 6), levels)
    opt = np.asarray(jax.vmap(optimal_return)(levels))
    final, rand = np.asarray(res.final_return), np.asarray(res.random_return)
    # 256 sampled episodes: a margin for sampling noise, far below what double counting
    # or a reward bug would add.
    tol = 0.1 + 0.05 * np.abs(opt)
    assert np.all(final <= opt + tol), (final, opt)
    assert np.all(rand <= opt + tol), (rand, opt)
    # The batch must hold levels where learning shows at all, or this proves little.
    assert np.sum(final > rand + 0.1) >= 3, (final, rand)


# Measured with 4 agent seeds at 2500 updates (seed-0 layouts): the fraction of the DP
# optimum that A2C reaches. Dense and the long levels plateau well below the optimum.
MIN_FRACTION = {"dense": 0.45, "sparse": 0.95, "long": 0.4, "longer": 0.75, "long_dense": 0.8}


@pytest.mark.slow
def test_a2c_on_the_handcrafted_levels_at_the_papers_lifetime():
    names = list(HANDCRAFTED_SPECS)
    seeds = 4
    levels = stack_levels([handcrafted_level(n, 0) for n in names for _ in range(seeds)])
    keys = jnp.stack([jax.random.PRNGKey(i) for _ in names for i in range(seeds)])
    train = make_train_batch(TAB, make_agent("tabular", TAB), A2C(), 2500, num_eval_episodes=256)
    res = train(keys, levels)
    final = np.asarray(res.final_return).reshape(len(names), seeds)
    rand = np.asarray(res.random_return).reshape(len(names), seeds).mean(axis=1)
    opt = np.asarray(jax.vmap(optimal_return)(stack_levels([handcrafted_level(n, 0) for n in names])))
    for i, name in enumerate(names):
        mean, sem = final[i].mean(), final[i].std(ddof=1) / np.sqrt(seeds)
        # Closes a large part of the gap between the random policy and the optimum.
        assert mean - rand[i] >= 0.4 * (opt[i] - rand[i]), (name, mean, rand[i], opt[i])
        assert mean >= MIN_FRACTION[name] * opt[i], (name, mean, opt[i])
        # Never above the optimum, beyond sampling noise of the evaluation episodes.
        assert mean - 3 * sem - 0.02 * abs(opt[i]) <= opt[i], (name, mean, sem, opt[i])
