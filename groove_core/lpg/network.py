"""The LPG network: a backward-in-time RNN over a trajectory that outputs π̂ and ŷ.

Per transition t it reads x_t = [r_t, d_t, γ, π_θ(a_t|s_t), e(y_θ(s_t)), e(y_θ(s_t+1))],
where e (``y_embed``) is one small embedding shared by both bootstrap vectors, so the
rule sees y only through a scalar it learned to read from it (which keeps it
invariant to the agent's state space). As in the public code, e's *output* for y_{t+1}
is zero where d_t = 1 (the episode ended at t, by termination or time limit: s_{t+1}
belongs to the next episode and must not be bootstrapped from), and the RNN's output
passes a ReLU before the two heads. Unlike the public code, x_t keeps γ (the LPG paper
has it; with one γ throughout it is a constant input). The RNN runs from the last step to the first,
so each output can look at the future of its own episode, as a return does; its state
is reset where an episode ended (d_t), so an output never sees the next episode.

Outputs per step: π̂ (a scalar that weighs ∇ log π) and ŷ (a categorical over n, the
target of the agent's y).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from groove_core.agents.networks import Y_DIM
from groove_core.lpg.cells import FusedGRUCell


@struct.dataclass
class LPGInputs:
    """One trajectory batch as the LPG network reads it (trailing batch dims B may be any)."""

    rewards: jax.Array  # [T, B]
    dones: jax.Array  # [T, B] bool; the episode ended after step t
    gamma: jax.Array  # [] discount the agent is asked to use
    pi_a: jax.Array  # [T, B] π_θ(a_t|s_t), a probability
    y_t: jax.Array  # [T, B, n] y_θ(s_t) as probabilities
    y_tp1: jax.Array  # [T, B, n] y_θ(s_t+1) as probabilities


class _ResetCell(nn.Module):
    """One backward step: drop the carried state at an episode end, then step the core."""

    hidden: int
    cell: str
    fused: bool = True

    @nn.compact
    def __call__(self, carry, xs):
        x, done = xs  # [B, F], [B]
        # done_t means s_{t+1} began a new episode: the carry (built from t+1 onwards)
        # belongs to that episode and must not reach step t.
        carry = jax.tree.map(lambda c: jnp.where(done[:, None], jnp.zeros_like(c), c), carry)
        if self.cell == "lstm":
            carry, h = nn.OptimizedLSTMCell(self.hidden, name="core")(carry, x)
        else:
            gru = FusedGRUCell if self.fused else nn.GRUCell
            carry, h = gru(self.hidden, name="core")(carry, x)
        return carry, h


def _backward_scan(cell):
    return nn.scan(cell, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0, reverse=True)


_BackwardScan = _backward_scan(_ResetCell)
# Each step under jax.checkpoint: the backward pass keeps only each step's carry and
# recomputes the step's gates from it. The meta-gradient differentiates this scan inside
# the K inner updates; without the checkpoint, autodiff stacks about ten [T, B, H]
# residuals per step and copies them again at every level of that nesting. Recomputing
# costs one more forward of the cell, and on the 2-core CPU the meta-step is faster
# (docs/benchmarks.md, "A faster meta-step"). It recomputes the same operations, so results
# do not change. prevent_cse=False is safe under scan (JAX's advice) and lets XLA fuse more.
_BackwardScanRemat = _backward_scan(nn.remat(_ResetCell, prevent_cse=False))


class LPGNetwork(nn.Module):
    hidden: int = 256
    cell: str = "lstm"  # "lstm" (the paper) or "gru" (the public code)
    y_dim: int = Y_DIM
    embed_width: int = 16
    # The fast recurrence: each step recomputed in the backward pass instead of its
    # activations stored (`_BackwardScanRemat`), and the GRU's gates in one matmul
    # (`cells.FusedGRUCell`). False: flax's GRUCell with every activation stored, the
    # plain reference the fast one is tested against. Parameters are the same either way.
    fast: bool = True

    def __call__(self, inputs: LPGInputs):
        """``(pi_hat [T, B], y_hat [T, B, n])`` with ŷ as probabilities."""
        pi_hat, y_logits = self.logits(inputs)
        return pi_hat, jax.nn.softmax(y_logits, axis=-1)

    @nn.compact
    def logits(self, inputs: LPGInputs):
        """``(pi_hat [T, B], y_hat_logits [T, B, n])``: ŷ unnormalised, for a stable log ŷ."""
        if self.cell not in ("lstm", "gru"):
            raise ValueError(f"unknown LPG cell {self.cell!r}; choose lstm or gru")
        t = inputs.rewards.shape[0]
        batch = inputs.rewards.shape[1:]
        dtype = jnp.result_type(inputs.rewards, inputs.pi_a, inputs.y_t)
        flat = lambda a: a.reshape((t, -1) + a.shape[1 + len(batch) :]).astype(dtype)  # noqa: E731
        rewards, dones, pi_a = flat(inputs.rewards), flat(inputs.dones), flat(inputs.pi_a)
        y_t, y_tp1 = flat(inputs.y_t), flat(inputs.y_tp1)

        # One embedding module applied to both: e(y_t) and e(y_t+1) share weights.
        embed = _YEmbed(self.embed_width, name="y_embed")
        gamma = jnp.broadcast_to(jnp.asarray(inputs.gamma, dtype), rewards.shape)
        e_tp1 = jnp.where(dones > 0, 0.0, embed(y_tp1))  # nothing to bootstrap across an episode end
        x = jnp.stack([rewards, dones, gamma, pi_a, embed(y_t), e_tp1], axis=-1)  # [T, B, 6]

        n = x.shape[1]
        if self.cell == "lstm":
            carry = (jnp.zeros((n, self.hidden), dtype), jnp.zeros((n, self.hidden), dtype))
        else:
            carry = jnp.zeros((n, self.hidden), dtype)
        scan = _BackwardScanRemat if self.fast else _BackwardScan
        _, h = scan(self.hidden, self.cell, self.fast, name="rnn")(carry, (x, inputs.dones.reshape(t, -1)))
        h = nn.relu(h)
        pi_hat = nn.Dense(1, name="pi_hat")(h)[..., 0]
        y_logits = nn.Dense(self.y_dim, name="y_hat")(h)
        return pi_hat.reshape((t,) + batch), y_logits.reshape((t,) + batch + (self.y_dim,))


class _YEmbed(nn.Module):
    width: int

    @nn.compact
    def __call__(self, y):  # [T, B, n] -> [T, B]
        h = nn.relu(nn.Dense(self.width, name="hidden")(y))
        return nn.Dense(1, name="out")(h)[..., 0]


def dummy_inputs(time: int = 2, batch: int = 1, y_dim: int = Y_DIM) -> LPGInputs:
    """Zero inputs of the given shape (for initialisation and shape inference)."""
    return LPGInputs(
        rewards=jnp.zeros((time, batch)),
        dones=jnp.zeros((time, batch), bool),
        gamma=jnp.float32(0.99),
        pi_a=jnp.zeros((time, batch)),
        y_t=jnp.full((time, batch, y_dim), 1.0 / y_dim),
        y_tp1=jnp.full((time, batch, y_dim), 1.0 / y_dim),
    )


def init_lpg(key: jax.Array, cfg) -> dict:
    """Fresh η for the LPG network described by ``cfg`` (an `LPGNetwork` or anything with
    its fields, e.g. an `LPGRule`)."""
    net = as_network(cfg)
    return net.init(key, dummy_inputs(y_dim=net.y_dim))


def as_network(cfg) -> LPGNetwork:
    if isinstance(cfg, LPGNetwork):
        return cfg
    return LPGNetwork(hidden=cfg.hidden, cell=cfg.cell, y_dim=cfg.y_dim, embed_width=cfg.embed_width)
