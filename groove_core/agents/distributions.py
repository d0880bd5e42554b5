"""The categorical-policy arithmetic every rule and rollout shares, written once."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def log_prob(logits: jax.Array, actions: jax.Array) -> jax.Array:
    """log π(a|s) for ``logits`` [..., A] and integer ``actions`` [...]."""
    return jnp.take_along_axis(jax.nn.log_softmax(logits), actions[..., None], axis=-1)[..., 0]


def entropy(logits: jax.Array) -> jax.Array:
    """Entropy of each categorical in ``logits`` [..., A] -> [...]."""
    logp = jax.nn.log_softmax(logits)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def normalise(x: jax.Array, eps: float = 1e-8) -> jax.Array:
    """``x`` standardised over all its elements (advantage normalisation over the batch)."""
    return (x - jnp.mean(x)) / (jnp.std(x) + eps)


def sample(key, logits: jax.Array):
    """``(action, log π(action))`` drawn from each categorical in ``logits`` [..., A]."""
    action = jax.random.categorical(key, logits)
    return action, log_prob(logits, action)
