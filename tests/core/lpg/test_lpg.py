"""The LPG network (shapes, backward in time, reset at episode ends) and the LPG rule."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.agents.networks import make_agent
from groove_core.envs.gridworld import MAX_CELLS, MAX_OBJECTS, GridWorld, Level
from groove_core.lpg.network import LPGInputs, LPGNetwork, init_lpg
from groove_core.lpg.rule import LPGRule
from groove_core.rollout import collect, reset_envs
from groove_core.rules import optim

T, B, N = 7, 3, 8


def _inputs(key, dones=None) -> LPGInputs:
    ks = jax.random.split(key, 4)
    y = jax.nn.softmax(jax.random.normal(ks[2], (T + 1, B, N)), axis=-1)
    return LPGInputs(
        rewards=jax.random.normal(ks[0], (T, B)),
        dones=jnp.zeros((T, B), bool) if dones is None else dones,
        gamma=jnp.float32(0.99),
        pi_a=jax.random.uniform(ks[1], (T, B)),
        y_t=y[:-1],
        y_tp1=y[1:],
    )


def _perturb(inputs: LPGInputs, steps, key) -> LPGInputs:
    """Inputs with rewards, π(a|s) and y changed where ``steps`` ([T] bool); dones kept."""
    ks = jax.random.split(key, 3)
    step = jnp.asarray(steps)[:, None]
    y = jax.nn.softmax(jax.random.normal(ks[2], (T, B, N)), axis=-1)
    return inputs.replace(
        rewards=jnp.where(step, inputs.rewards + 1.0 + jax.random.normal(ks[0], (T, B)), inputs.rewards),
        pi_a=jnp.where(step, jax.random.uniform(ks[1], (T, B)), inputs.pi_a),
        y_t=jnp.where(step[..., None], y, inputs.y_t),
        y_tp1=jnp.where(step[..., None], jnp.roll(y, 1, axis=0), inputs.y_tp1),
    )


@pytest.fixture(scope="module", params=["lstm", "gru"])
def net_and_params(request):
    net = LPGNetwork(hidden=16, cell=request.param)
    params = init_lpg(jax.random.PRNGKey(0), net)
    return net, params, jax.jit(net.apply)


def test_network_shapes_and_outputs(net_and_params):
    _, params, apply = net_and_params
    pi_hat, y_hat = apply(params, _inputs(jax.random.PRNGKey(1)))
    chex.assert_shape(pi_hat, (T, B))
    chex.assert_shape(y_hat, (T, B, N))
    chex.assert_tree_all_finite((pi_hat, y_hat))
    np.testing.assert_allclose(jnp.sum(y_hat, -1), 1.0, rtol=1e-5)
    assert jnp.all(y_hat > 0)
    # Not a constant function of its inputs.
    assert float(jnp.std(pi_hat)) > 1e-4


def test_network_y_embedding_is_shared_and_named(net_and_params):
    _, params, _ = net_and_params
    assert "y_embed" in params["params"]
    # One embedding for both y_t and y_t+1: a single input-width-n kernel in the network.
    n_kernels = [
        path
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
        if getattr(path[-1], "key", None) == "kernel" and leaf.shape[0] == N
    ]
    assert len(n_kernels) == 1, n_kernels


@pytest.mark.parametrize("t0", [0, 3, T - 1])
def test_network_runs_backward_in_time(net_and_params, t0):
    _, params, apply = net_and_params
    base = _inputs(jax.random.PRNGKey(2))
    pi0, y0 = apply(params, base)
    # Changing the past (steps ≤ t0) leaves every later output exactly as it was ...
    pi1, y1 = apply(params, _perturb(base, jnp.arange(T) <= t0, jax.random.PRNGKey(3)))
    np.testing.assert_array_equal(pi1[t0 + 1 :], pi0[t0 + 1 :])
    np.testing.assert_array_equal(y1[t0 + 1 :], y0[t0 + 1 :])
    assert jnp.all(jnp.abs(pi1[t0] - pi0[t0]) > 1e-7)
    # ... while changing step t0 alone reaches every output up to it.
    pi2, _ = apply(params, _perturb(base, jnp.arange(T) == t0, jax.random.PRNGKey(3)))
    assert jnp.all(jnp.abs(pi2[: t0 + 1] - pi0[: t0 + 1]) > 1e-7)
    np.testing.assert_array_equal(pi2[t0 + 1 :], pi0[t0 + 1 :])


def test_network_resets_at_episode_ends(net_and_params):
    _, params, apply = net_and_params
    end = 2  # the episode of steps 0..2 ends after step 2 (in env 0 only)
    dones = jnp.zeros((T, B), bool).at[end, 0].set(True)
    base = _inputs(jax.random.PRNGKey(4), dones)
    pi0, y0 = apply(params, base)
    pi1, y1 = apply(params, _perturb(base, jnp.arange(T) > end, jax.random.PRNGKey(5)))
    # The next episode (steps > end) cannot reach the outputs of the one that ended.
    np.testing.assert_array_equal(pi1[: end + 1, 0], pi0[: end + 1, 0])
    np.testing.assert_array_equal(y1[: end + 1, 0], y0[: end + 1, 0])
    # Where no episode ended (env 1), the same perturbation does reach back.
    assert jnp.all(jnp.abs(pi1[: end + 1, 1] - pi0[: end + 1, 1]) > 1e-7)
    # The done flag itself is an input at its own step.
    pi2, _ = apply(params, base.replace(dones=jnp.zeros((T, B), bool)))
    assert abs(float(pi2[end, 0] - pi0[end, 0])) > 1e-7


def test_network_does_not_bootstrap_across_an_episode_end(net_and_params):
    """y_θ(s_{t+1}) where d_t = 1 is the next episode's first state: its embedding is
    zeroed, so changing it changes no output; where d_t = 0 it does."""
    _, params, apply = net_and_params
    dones = jnp.zeros((T, B), bool).at[2, 0].set(True)
    base = _inputs(jax.random.PRNGKey(6), dones)
    other = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(7), base.y_tp1.shape), axis=-1)
    at_end = jnp.zeros((T, B), bool).at[2, 0].set(True)[..., None]
    pi0, y0 = apply(params, base)
    pi1, y1 = apply(params, base.replace(y_tp1=jnp.where(at_end, other, base.y_tp1)))
    np.testing.assert_array_equal(pi1, pi0)
    np.testing.assert_array_equal(y1, y0)
    not_end = jnp.zeros((T, B), bool).at[2, 1].set(True)[..., None]
    pi2, _ = apply(params, base.replace(y_tp1=jnp.where(not_end, other, base.y_tp1)))
    assert abs(float(pi2[2, 1] - pi0[2, 1])) > 1e-7


# --- the rule ---------------------------------------------------------------------


def _small_level() -> Level:
    """A 3×3 room, start in the corner, a +1 object next to it that respawns often."""
    valid = jnp.arange(MAX_OBJECTS) < 1
    f = lambda v: jnp.where(valid, v, 0.0).astype(jnp.float32)  # noqa: E731
    return Level(
        height=jnp.int32(3),
        width=jnp.int32(3),
        walls=jnp.zeros(MAX_CELLS, bool),
        start=jnp.int32(0),
        obj_cell=jnp.zeros(MAX_OBJECTS, jnp.int32).at[0].set(1),
        obj_valid=valid,
        obj_reward=f(1.0),
        obj_p_terminate=f(0.5),
        obj_p_respawn=f(0.5),
        max_steps=jnp.int32(4),
        lifetime=jnp.int32(10),
    )


@pytest.fixture(scope="module")
def rule_setup():
    env = GridWorld()
    agent = make_agent("tabular", env)
    rule = LPGRule(hidden=8)
    level = _small_level()
    params = agent.init(jax.random.PRNGKey(0), jnp.zeros((1,), jnp.int32))
    # A non-uniform agent, so the LPG inputs vary.
    params = jax.tree.map(lambda p: jax.random.normal(jax.random.PRNGKey(1), p.shape) * 0.3, params)
    env_state = reset_envs(jax.random.PRNGKey(2), env, level, 8)
    rollout, _ = collect(
        jax.random.PRNGKey(3), env, lambda o: agent.apply(params, o).logits, env_state, level, 6
    )
    eta = init_lpg(jax.random.PRNGKey(4), rule)
    start = optim.init_state(rule, params)
    update = jax.jit(lambda eta: optim.update(rule, jax.random.PRNGKey(5), agent, params, start, rollout, eta))
    return agent, rule, params, rollout, eta, update


def _constant_eta(eta, pi_hat: float, y_logits):
    """η whose network outputs π̂ ≡ pi_hat and ŷ ≡ softmax(y_logits) whatever its inputs."""
    p = jax.tree.map(lambda a: a, eta)
    p["params"]["pi_hat"] = {"kernel": jnp.zeros_like(p["params"]["pi_hat"]["kernel"]), "bias": jnp.array([pi_hat])}
    p["params"]["y_hat"] = {"kernel": jnp.zeros_like(p["params"]["y_hat"]["kernel"]), "bias": jnp.asarray(y_logits)}
    return p


def _visited(rollout):
    return np.unique(np.asarray(rollout.obs[:-1]))


def test_rule_update_finite_and_moves_only_policy_and_y(rule_setup):
    agent, rule, params, rollout, eta, update = rule_setup
    new, _, metrics = update(eta)
    chex.assert_tree_all_finite((new, metrics))
    p, q = params["params"], new["params"]
    # The value head belongs to the critic, never to the LPG rule.
    np.testing.assert_array_equal(q["value"], p["value"])
    visited = _visited(rollout)
    for head in ("policy", "y"):
        changed = np.any(np.asarray(q[head] != p[head]), axis=-1)
        assert changed[visited].all(), head
        # A table row the rollout never saw is untouched.
        assert changed.sum() == len(visited), head
    assert 0.0 < float(metrics["grad_norm_policy"]) and 0.0 < float(metrics["grad_norm_y"])


def test_rule_pi_hat_sign_moves_log_prob_of_taken_actions(rule_setup):
    agent, rule, params, rollout, eta, update = rule_setup

    def mean_log_prob(p):
        logits = agent.apply(p, rollout.obs[:-1]).logits
        return jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(logits), rollout.actions[..., None], -1))

    # At lr 40 a step overshoots, so compare directions: π̂ > 0 ascends log π(a|s), π̂ < 0
    # descends it.
    ascent = jax.grad(mean_log_prob)(params)

    def along(new):
        return float(sum(jnp.sum((a - b) * g) for a, b, g in zip(*map(jax.tree.leaves, (new, params, ascent)))))

    up, _, _ = update(_constant_eta(eta, 1.0, jnp.zeros(N)))
    down, _, _ = update(_constant_eta(eta, -1.0, jnp.zeros(N)))
    assert along(up) > 1e-4
    assert along(down) < -1e-4


def test_rule_y_moves_toward_y_hat(rule_setup):
    agent, rule, params, rollout, eta, update = rule_setup
    target_logits = jnp.arange(N, dtype=jnp.float32)
    target = jax.nn.softmax(target_logits)

    def kl_to_target(p):
        log_y = jax.nn.log_softmax(agent.apply(p, rollout.obs[:-1]).y)
        return float(jnp.mean(jnp.sum(jnp.exp(log_y) * (log_y - jnp.log(target)), -1)))

    new, _, metrics = update(_constant_eta(eta, 0.0, target_logits))
    assert kl_to_target(new) < kl_to_target(params) - 1e-3
    # π̂ ≡ 0 leaves the policy where it was.
    np.testing.assert_allclose(new["params"]["policy"], params["params"]["policy"], atol=1e-6)
    np.testing.assert_allclose(metrics["y_hat_l2"], jnp.sum(target**2), rtol=1e-5)


def test_rule_update_is_differentiable_in_eta(rule_setup):
    agent, rule, params, rollout, eta, _ = rule_setup

    def moved(eta):
        start = optim.init_state(rule, params)
        new, _, _ = optim.update(rule, jax.random.PRNGKey(5), agent, params, start, rollout, eta)
        return jnp.sum(new["params"]["policy"] * params["params"]["policy"])

    g = jax.jit(jax.grad(moved))(eta)
    chex.assert_tree_all_finite(g)
    assert float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(g)))) > 0


def test_rule_clip_bounds_the_step(rule_setup):
    agent, rule, params, rollout, eta, update = rule_setup
    new, _, metrics = update(_constant_eta(eta, 50.0, jnp.zeros(N)))
    step = jax.tree.map(lambda a, b: a - b, new, params)["params"]
    # SGD after each network's own clip of 0.5: ‖Δ_policy‖ ≤ 40 · 0.5 and ‖Δ_y‖ ≤ 4 · 0.5,
    # each at its bound where its own gradient is larger than the clip.
    norm = lambda t: float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(t))))  # noqa: E731
    for head, lr in (("policy", rule.policy_lr), ("y", rule.y_lr)):
        if float(metrics[f"grad_norm_{head}"]) > rule.clip:
            assert norm(step[head]) == pytest.approx(lr * rule.clip, rel=1e-4), head
        assert norm(step[head]) <= lr * rule.clip * (1 + 1e-5)
    assert float(metrics["grad_norm_policy"]) > rule.clip


def test_unknown_cell_and_optimizer_are_rejected():
    with pytest.raises(ValueError, match="cell"):
        init_lpg(jax.random.PRNGKey(0), LPGNetwork(hidden=4, cell="rnn"))
    with pytest.raises(ValueError, match="optimizer"):
        optim.init_state(LPGRule(optimizer="rmsprop"), {"params": {"policy": jnp.zeros(2)}})
