"""A2C: the hand-designed antagonist of algorithmic regret, as an `UpdateRule`.

One update from one rollout: policy gradient with GAE(γ, λ) advantages normalised over
the batch, an entropy bonus, and the plain mean squared error of the value toward the
λ-returns (no ½, as the public code). Actor and critic are separate networks, each
clipped by its own global norm. The defaults are the public code's tabular Grid-World
settings (SGD, actor 40, critic 4, clip 0.5, entropy 0.01, γ 0.99, λ 0.95). For MinAtar's
MLP agents the paper uses Adam 5e-4: ``A2C(opt=NetworkOptimizer("adam", 5e-4, 5e-4))``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from groove_core.agents.distributions import entropy, log_prob, normalise
from groove_core.rollout import Rollout, gae
from groove_core.rules.optim import NetworkOptimizer, one_batch


@dataclasses.dataclass(frozen=True)
class A2C:
    gamma: float = 0.99
    gae_lambda: float = 0.95
    entropy_coef: float = 0.01
    # The networks are separate, so this only scales the critic's own gradient (before
    # its own clip); 1 is the public code's plain MSE.
    value_coef: float = 1.0
    normalise_advantages: bool = True
    opt: NetworkOptimizer = NetworkOptimizer()

    def prepare(self, key, agent, agent_params, rollout: Rollout, meta_params=None):
        return one_batch(rollout)  # one step on the whole rollout

    def loss(self, agent_params, agent, rollout: Rollout):
        out = agent.apply(agent_params, rollout.obs)  # logits [T+1, E, A], value [T+1, E]
        values = jax.lax.stop_gradient(out.value)
        adv, targets = gae(rollout.rewards, values, rollout.dones, self.gamma, self.gae_lambda)
        if self.normalise_advantages:
            adv = normalise(adv)
        logits = out.logits[:-1]
        pg_loss = -jnp.mean(log_prob(logits, rollout.actions) * adv)
        value_loss = jnp.mean(jnp.square(targets - out.value[:-1]))
        ent = jnp.mean(entropy(logits))
        total = pg_loss + self.value_coef * value_loss - self.entropy_coef * ent
        return total, {"loss": total, "pg_loss": pg_loss, "value_loss": value_loss, "entropy": ent}
