"""A GRU cell with flax's `nn.GRUCell` parameters and arithmetic, its gates in one matmul.

flax's GRUCell applies six Dense layers per step (three on the input, three on the
state), so the LPG network's backward scan runs six small matmuls per step forward and
twelve more in the backward pass. This cell concatenates the three kernels of each side
and runs one matmul per side, split into the gates afterwards, as flax's
`OptimizedLSTMCell` does for the LSTM. On the 2-core CPU a [B, H] × [H, 3H] matmul keeps
both cores busier than three [H, H] ones (docs/benchmarks.md, "A faster meta-step").

Parameters have the same names, shapes and initialisers as `nn.GRUCell`'s, so both read
the same η and a fresh η is drawn identically; each output element is the same sum of
products, in an order the matmul kernel may change (float reordering only).
"""

from __future__ import annotations

from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

GATES = ("r", "z", "n")


class _Dense(nn.Module):
    """The kernel (and bias) of a `nn.Dense` of this name, created as `nn.Dense` creates them."""

    features: int
    use_bias: bool
    kernel_init: Callable[..., Any]

    @nn.compact
    def __call__(self, in_features: int):
        kernel = self.param("kernel", self.kernel_init, (in_features, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32) if self.use_bias else None
        return kernel, bias


class FusedGRUCell(nn.Module):
    """``(h, x) -> (h', h')`` with r = σ(W_ir x + b_ir + W_hr h), z likewise,
    n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn)), h' = (1 − z) ⊙ n + z ⊙ h."""

    features: int

    @nn.compact
    def __call__(self, carry, inputs):
        h = carry
        # nn.GRUCell's initialisers: lecun_normal (flax's Dense default) and orthogonal.
        lecun, orthogonal = nn.initializers.lecun_normal(), nn.initializers.orthogonal()
        i = [_Dense(self.features, True, lecun, name=f"i{g}")(inputs.shape[-1]) for g in GATES]
        hh = [_Dense(self.features, g == "n", orthogonal, name=f"h{g}")(self.features) for g in GATES]
        w_i = jnp.concatenate([k for k, _ in i], axis=-1)  # [F, 3H]
        b_i = jnp.concatenate([b for _, b in i], axis=-1)
        w_h = jnp.concatenate([k for k, _ in hh], axis=-1)  # [H, 3H]
        # jnp.split, not slicing: its transpose is one concatenate, a slice's is a pad per gate.
        x_r, x_z, x_n = jnp.split(inputs @ w_i + b_i, 3, axis=-1)
        h_r, h_z, h_n = jnp.split(h @ w_h, 3, axis=-1)
        r = jax.nn.sigmoid(x_r + h_r)
        z = jax.nn.sigmoid(x_z + h_z)
        n = jnp.tanh(x_n + r * (h_n + hh[2][1]))
        new_h = (1.0 - z) * n + z * h
        return new_h, new_h
