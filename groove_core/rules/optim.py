"""The update-rule interface, and the one optimiser step that serves every rule.

As in disco_rl, a rule gives losses and nothing else: `UpdateRule.prepare` turns a rollout
into the update's minibatches, stacked on a leading axis (one optimiser step each),
holding everything the loss needs that is a constant to ∇θ (LPG's π̂ and ŷ, which stay
differentiable in η; PPO's advantages and old log-probabilities; a critic's targets);
`UpdateRule.loss` is differentiated in θ. `update` takes the steps, the same for A2C, PPO,
LPG's agent update and the critic of LPG's meta-objective (`ValueCritic`), and
`init_state` starts their optimiser state; a rule only names its `NetworkOptimizer` (``opt``).

Agents are three separate networks, named by their top-level module: ``policy`` (the
actor), ``y`` (LPG's bootstrap vector) and ``value`` (a critic); tabular agents are three
tables of the same names. As in the public code, each network is clipped by *its own*
global gradient norm and stepped with its own learning rate; a rate of 0 leaves a network
to another rule (LPG's value network is the critic's).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import optax

from groove_core.rollout import Rollout, gae

GROUPS = ("policy", "y", "value")

# Keeps the gradient of a global norm finite at an all-zero gradient (sqrt'(0) = ∞
# would turn a meta-gradient through the update into NaN even where clipping is inactive).
_NORM_FLOOR = 1e-30


def param_group(path) -> str:
    """The network a parameter belongs to, from its pytree path: the name under Flax's
    top-level ``params`` collection (``policy``, ``y`` or ``value``)."""
    names = [getattr(k, "key", getattr(k, "name", None)) for k in path]
    if names and names[0] == "params":
        names = names[1:]
    if not names or names[0] not in GROUPS:
        raise ValueError(f"parameter {'/'.join(map(str, names))} belongs to no network of {GROUPS}")
    return names[0]


def param_groups(params):
    """A pytree like ``params`` holding each leaf's network name."""
    return jax.tree_util.tree_map_with_path(lambda p, _: param_group(p), params)


def clip_by_global_norm(grads, max_norm: float | None):
    """``(clipped grads, pre-clip norm)``, with a finite derivative everywhere."""
    sq = sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads))
    norm = jnp.sqrt(jnp.maximum(sq, _NORM_FLOOR))
    if max_norm is None:
        return grads, norm
    scale = jnp.minimum(1.0, max_norm / norm)
    return jax.tree.map(lambda g: g * scale.astype(g.dtype), grads), norm


def clip_each_network(grads, max_norm: float | None):
    """``(grads, {network: pre-clip norm})``: each network's gradient clipped by its own
    global norm."""
    labels = param_groups(grads)
    scales, norms = {}, {}
    for g in GROUPS:
        part = [x for x, lab in zip(jax.tree.leaves(grads), jax.tree.leaves(labels)) if lab == g]
        if not part:
            continue
        _, norms[g] = clip_by_global_norm(part, None)
        scales[g] = 1.0 if max_norm is None else jnp.minimum(1.0, max_norm / norms[g])
    return jax.tree.map(lambda x, lab: x * jnp.asarray(scales[lab], x.dtype), grads, labels), norms


@dataclasses.dataclass(frozen=True)
class NetworkOptimizer:
    """Per network: clip by its own global norm, then SGD or Adam at its own rate.

    A network with learning rate 0 is frozen with ``set_to_zero`` (no Adam moments are
    kept for it), which is how A2C and
    PPO leave LPG's y network alone and LPG leaves the value network to the critic.
    ``eps_root`` > 0 keeps Adam's square root differentiable at zero second moments (for a
    meta-gradient through the step).
    """

    optimizer: str = "sgd"  # "sgd" | "adam"
    policy_lr: float = 40.0
    value_lr: float = 4.0
    y_lr: float = 0.0
    max_grad_norm: float | None = 0.5
    eps_root: float = 0.0

    def __post_init__(self):
        if self.optimizer not in ("sgd", "adam"):
            raise ValueError(f"unknown optimizer {self.optimizer!r}; choose sgd or adam")

    def lrs(self) -> dict[str, float]:
        return {"policy": self.policy_lr, "y": self.y_lr, "value": self.value_lr}

    def build(self) -> optax.GradientTransformation:
        """The per-network step, without the clipping (`step` clips first)."""
        def base(lr):
            return optax.sgd(lr) if self.optimizer == "sgd" else optax.adam(lr, eps_root=self.eps_root)

        transforms = {g: (base(lr) if lr else optax.set_to_zero()) for g, lr in self.lrs().items()}
        return optax.multi_transform(transforms, param_groups)

    def init(self, params):
        return self.build().init(params)

    def step(self, grads, opt_state, params):
        """``(params, opt_state, {network: gradient norm before clipping})``."""
        grads, norms = clip_each_network(grads, self.max_grad_norm)
        updates, opt_state = self.build().update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, norms


class UpdateRule(Protocol):
    """What a rule gives: its optimiser, its minibatches, its loss."""

    @property
    def opt(self) -> NetworkOptimizer: ...

    def prepare(self, key, agent, agent_params, rollout: Rollout, meta_params) -> Any:
        """The update's minibatches from ``rollout`` under the pre-update θ, stacked on a
        leading axis [S, ...]: one optimiser step each, in order. Constants to ∇θ."""

    def loss(self, agent_params, agent, batch) -> tuple[jax.Array, dict]:
        """The loss of one minibatch, differentiated in θ, and its metrics (scalars)."""


def init_state(rule: UpdateRule, agent_params):
    """The optimiser state ``rule``'s update starts from."""
    return rule.opt.init(agent_params)


def update(rule: UpdateRule, key, agent, agent_params, opt_state, rollout: Rollout, meta_params=None):
    """One update of θ by ``rule`` from ``rollout``: an optimiser step per minibatch of
    `UpdateRule.prepare`. Returns ``(agent_params, opt_state, metrics)``, the metrics of
    the last minibatch (the state the update ends in) with each network's gradient norm;
    differentiable in η (``meta_params``) when the rule's minibatches are."""
    batches = rule.prepare(key, agent, agent_params, rollout, meta_params)
    grad_fn = jax.grad(rule.loss, has_aux=True)

    def _step(carry, batch):
        params, state = carry
        grads, metrics = grad_fn(params, agent, batch)
        params, state, norms = rule.opt.step(grads, state, params)
        return (params, state), {**metrics, **{f"grad_norm_{g}": n for g, n in norms.items()}}

    if jax.tree.leaves(batches)[0].shape[0] == 1:  # one step (A2C, LPG, the critic): no loop
        (agent_params, opt_state), metrics = _step((agent_params, opt_state), jax.tree.map(lambda x: x[0], batches))
        return agent_params, opt_state, metrics
    (agent_params, opt_state), metrics = jax.lax.scan(_step, (agent_params, opt_state), batches)
    return agent_params, opt_state, jax.tree.map(lambda m: m[-1], metrics)


def one_batch(tree):
    """A whole rollout (and what comes with it) as the only minibatch: a leading axis of 1."""
    return jax.tree.map(lambda x: jnp.asarray(x)[None], tree)


@dataclasses.dataclass(frozen=True)
class ValueCritic:
    """The critic of LPG's meta-objective as a rule: one step of the value network toward
    λ-return targets, ½ MSE (the public code's), under its own optimiser. Nothing of it
    carries η: the targets come from θ with the gradient stopped, and the caller stops
    the gradient into θ too (`lpg.meta`)."""

    gamma: float = 0.99
    gae_lambda: float = 0.95
    lr: float = 4.0
    clip: float | None = 0.5

    @property
    def opt(self) -> NetworkOptimizer:
        return NetworkOptimizer("sgd", policy_lr=0.0, value_lr=self.lr, y_lr=0.0, max_grad_norm=self.clip)

    def prepare(self, key, agent, agent_params, rollout: Rollout, meta_params=None):
        values = agent.apply(jax.lax.stop_gradient(agent_params), rollout.obs).value  # [T+1, E]
        _, targets = gae(rollout.rewards, values, rollout.dones, self.gamma, self.gae_lambda)
        return one_batch((rollout.obs[:-1], jax.lax.stop_gradient(targets)))

    def loss(self, agent_params, agent, batch):
        obs, targets = batch
        loss = 0.5 * jnp.mean(jnp.square(agent.apply(agent_params, obs).value - targets))
        return loss, {"critic_loss": loss}
