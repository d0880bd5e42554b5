"""The agent update driven by the LPG network: the learned update rule F_η.

From a rollout the LPG network produces π̂_t and ŷ_t; the agent then descends

    L(θ) = −mean_t[log π_θ(a_t|s_t) · π̂_t] + α_y · mean_t[KL(y_θ(s_t) ‖ ŷ_t)],

i.e. Δθ ∝ ∇θ log π·π̂ − α_y ∇θ KL(y_θ ‖ ŷ). π̂ and ŷ are constants to ∇θ: the
network's inputs (π_θ(a|s), y_θ) are read from θ but carry no gradient into this
update. The value head is not the rule's: its update is zeroed (the meta-objective's
critic trains it separately, in `meta.py`).

The update is differentiable in η (``meta_params``). Whether the meta-gradient also
follows θ_k into the network's *inputs* is ``meta_grad_through_inputs``; see `meta.py`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from groove_core.agents.distributions import log_prob
from groove_core.agents.networks import Y_DIM
from groove_core.lpg.network import LPGInputs, LPGNetwork
from groove_core.rollout import Rollout
from groove_core.rules.optim import NetworkOptimizer, one_batch


@dataclasses.dataclass(frozen=True)
class LPGRule:
    """F_η as an `UpdateRule`; ``meta_params`` is η (see `network.init_lpg`)."""

    # The LPG network (same fields as `LPGNetwork`).
    hidden: int = 256
    cell: str = "lstm"
    y_dim: int = Y_DIM
    embed_width: int = 16
    # The agent update.
    alpha_y: float = 0.5
    policy_lr: float = 40.0  # the policy network
    y_lr: float = 4.0  # the y network: the public code's "bootstrap head" rate
    clip: float | None = 0.5  # each network's own global grad-norm clip; None: no clipping
    gamma: float = 0.99  # the γ input of the LPG network
    # "sgd" for tabular agents (the paper); "adam" for deep agents (MinAtar, Atari).
    # Adam keeps eps_root > 0 so its sqrt stays differentiable at zero second moments.
    optimizer: str = "sgd"
    meta_grad_through_inputs: bool = True

    @property
    def network(self) -> LPGNetwork:
        return LPGNetwork(hidden=self.hidden, cell=self.cell, y_dim=self.y_dim, embed_width=self.embed_width)

    @property
    def opt(self) -> NetworkOptimizer:
        """Policy and y networks, each clipped by its own norm; the value network is the
        meta-objective critic's (`rules.optim.ValueCritic`), never the rule's."""
        # Adam keeps eps_root > 0 so its sqrt stays differentiable for the meta-gradient.
        return NetworkOptimizer(self.optimizer, policy_lr=self.policy_lr, value_lr=0.0, y_lr=self.y_lr,
                                max_grad_norm=self.clip, eps_root=1e-8)

    def lpg_inputs(self, agent_out, rollout: Rollout) -> LPGInputs:
        """The network's view of a rollout under the agent outputs ``agent_out`` ([T+1, E])."""
        log_pi_a = log_prob(agent_out.logits[:-1], rollout.actions)  # [T, E]
        y = jax.nn.softmax(agent_out.y, axis=-1)  # [T+1, E, n]
        return LPGInputs(
            rewards=rollout.rewards,
            dones=rollout.dones,
            gamma=jnp.asarray(self.gamma, rollout.rewards.dtype),
            pi_a=jnp.exp(log_pi_a),
            y_t=y[:-1],
            y_tp1=y[1:],
        )

    def prepare(self, key, agent, agent_params, rollout: Rollout, meta_params):
        """The one minibatch: the rollout with π̂ and log ŷ under the pre-update θ,
        constants to ∇θ, differentiable in η."""
        inputs = self.lpg_inputs(agent.apply(agent_params, rollout.obs), rollout)
        if not self.meta_grad_through_inputs:
            inputs = jax.lax.stop_gradient(inputs)
        pi_hat, y_hat_logits = self.network.apply(meta_params, inputs, method="logits")
        return one_batch((rollout, pi_hat, jax.nn.log_softmax(y_hat_logits, axis=-1)))  # [T, E], [T, E, n]

    def loss(self, agent_params, agent, batch):
        """L(θ) = −mean[log π_θ(a|s)·π̂] + α_y mean[KL(y_θ ‖ ŷ)], and the metrics; the
        β2/β3 regularisers ``pi_hat_l2`` = mean π̂², ``y_hat_l2`` = mean ‖ŷ‖² are
        differentiable in η."""
        rollout, pi_hat, log_y_hat = batch
        out = agent.apply(agent_params, rollout.obs[:-1])
        log_y = jax.nn.log_softmax(out.y, axis=-1)
        kl = jnp.mean(jnp.sum(jnp.exp(log_y) * (log_y - log_y_hat), axis=-1))  # KL(y_θ ‖ ŷ)
        pg = -jnp.mean(log_prob(out.logits, rollout.actions) * pi_hat)
        y_hat = jnp.exp(log_y_hat)
        metrics = {
            "pi_hat_l2": jnp.mean(jnp.square(pi_hat)),
            "y_hat_l2": jnp.mean(jnp.sum(jnp.square(y_hat), axis=-1)),
            "pi_hat_mean": jnp.mean(pi_hat),
            "pi_hat_std": jnp.std(pi_hat),
            "kl_y": kl,
            "pg_loss": pg,
        }
        return pg + self.alpha_y * kl, metrics
