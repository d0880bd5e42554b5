"""The update-rule interface and the optimiser step every rule shares.

An `UpdateRule` is a loss and an optimiser factory, as in disco_rl's update-rule base:
``prepare`` computes whatever the loss needs from the parameters before the update (for
LPG, the network's π̂ and ŷ, which must be constants to ∇θ), ``loss`` is differentiated
in θ, and `apply_update` takes the one optimiser step. A2C, PPO and LPG therefore share
the head grouping, the clipping and the step.

Agents are three separate networks, named by their top-level module: ``policy`` (the
actor), ``y`` (LPG's bootstrap vector) and ``value`` (a critic); tabular agents are three
tables of the same names. As in the public code, each network is clipped by *its own*
global gradient norm and stepped with its own learning rate.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import optax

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
class HeadOptimizer:
    """Per network: clip by its own global norm, then SGD or Adam at its own rate.

    A network with learning rate 0 is frozen with ``set_to_zero`` (no Adam moments are
    kept for it), which is how A2C and PPO leave LPG's y network alone and LPG leaves the
    value network to the meta-objective's critic. ``eps_root`` > 0 keeps Adam's square
    root differentiable at zero second moments (for a meta-gradient through the step).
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
    opt: HeadOptimizer

    def init(self, agent_params) -> Any: ...

    def prepare(self, key, agent, agent_params, rollout, meta_params) -> Any:
        """What ``loss`` needs from the parameters before the update (constants to ∇θ)."""

    def loss(self, agent_params, agent, rollout, context) -> tuple[jax.Array, dict]: ...


def apply_update(rule, key, agent, agent_params, opt_state, rollout, meta_params=None):
    """One update of θ by ``rule`` from ``rollout``: ``(agent_params, opt_state, metrics)``."""
    context = rule.prepare(key, agent, agent_params, rollout, meta_params)
    grads, metrics = jax.grad(rule.loss, has_aux=True)(agent_params, agent, rollout, context)
    agent_params, opt_state, norms = rule.opt.step(grads, opt_state, agent_params)
    return agent_params, opt_state, {**metrics, **{f"grad_norm_{g}": n for g, n in norms.items()}}
