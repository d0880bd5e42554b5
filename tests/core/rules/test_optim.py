"""The one update-rule interface and the one optimiser step (`groove_core.rules.optim`):
every rule of the project has the same shape, and the step that serves them all does what
each rule's own definition says (checked here for the critic of LPG's meta-objective,
against the step written out by hand)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import GridWorld
from groove_core.lpg.rule import LPGRule
from groove_core.rollout import gae
from groove_core.rules import optim
from groove_core.rules.a2c import A2C
from groove_core.rules.ppo import PPO

from tiny_levels import dense_rollout

ENV = GridWorld("tabular")
AGENT = make_agent("tabular", ENV)


@pytest.fixture(scope="module")
def setup():
    return dense_rollout(ENV, AGENT, noise=0.3)


@pytest.mark.parametrize("rule", [A2C(), PPO(), LPGRule(), optim.ValueCritic()], ids=lambda r: type(r).__name__)
def test_every_rule_gives_minibatches_and_a_loss_and_names_its_optimiser(rule):
    assert isinstance(rule.opt, optim.NetworkOptimizer)
    assert callable(rule.prepare) and callable(rule.loss)
    # No rule steps itself: the one `optim.update` does, for all of them.
    assert not hasattr(rule, "update") and not hasattr(rule, "init")


def test_the_critic_is_one_clipped_sgd_step_of_the_value_network(setup):
    params, rollout = setup
    critic = optim.ValueCritic(gamma=0.99, gae_lambda=0.95, lr=4.0, clip=0.05)  # a clip that bites
    new, _, metrics = jax.jit(lambda p, r: optim.update(critic, None, AGENT, p, optim.init_state(critic, p), r))(
        params, rollout)

    # By hand: ½ MSE of V to the λ-returns of the values before the step, the value
    # network's gradient clipped by its own norm, one SGD step; nothing else moves.
    _, targets = gae(rollout.rewards, AGENT.apply(params, rollout.obs).value, rollout.dones, 0.99, 0.95)

    def half_mse(value):
        p = {**params, "params": {**params["params"], "value": value}}
        return 0.5 * jnp.mean(jnp.square(AGENT.apply(p, rollout.obs[:-1]).value - targets))

    value = params["params"]["value"]
    loss, grad = jax.value_and_grad(half_mse)(value)
    norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grad)))
    assert float(norm) > 0.05  # so the clip is exercised
    want = jax.tree.map(lambda v, g: v - 4.0 * g * (0.05 / norm), value, grad)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), new["params"]["value"], want)
    for name in ("policy", "y"):
        jax.tree.map(np.testing.assert_array_equal, new["params"][name], params["params"][name])
    assert float(metrics["critic_loss"]) == pytest.approx(float(loss), rel=1e-6)
