"""PPO as an `UpdateRule`: the clipped surrogate over several epochs of minibatches.

One agent update consumes one rollout (T × E transitions, 20 × 64 in the paper's setup):
GAE(γ, λ) advantages and λ-return targets are computed once with the values before the
update, then ``num_epochs`` passes each shuffle the T·E transitions (the rule's ``key``)
into ``num_minibatches`` minibatches, one optimiser step each. Advantages are normalised
per minibatch. Each minibatch takes the optimiser step every rule shares
(`rules.optim.update`: actor and critic each clipped by its own norm).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from groove_core.rollout import Rollout, gae
from groove_core.agents.distributions import entropy, log_prob, normalise
from groove_core.rules.optim import NetworkOptimizer


@dataclasses.dataclass(frozen=True)
class PPO:
    clip_eps: float = 0.2
    num_epochs: int = 4
    num_minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    entropy_coef: float = 0.01
    value_coef: float = 1.0  # the critic's plain MSE, as A2C's (one full-batch epoch of PPO is an A2C step)
    normalise_advantages: bool = True
    # 16 optimiser steps per rollout instead of A2C's one, so smaller tabular steps: with
    # actor/critic 10/1 (on a ¼ MSE then, so 0.25 on the plain MSE now), 500 updates
    # reached about A2C's 2500-update returns on all five handcrafted levels; with A2C's
    # 40/4, Long Dense stalled at 22 (A2C 40, optimum 43).
    opt: NetworkOptimizer = NetworkOptimizer(policy_lr=10.0, value_lr=0.25)

    def prepare(self, key, agent, agent_params, rollout: Rollout, meta_params=None):
        """``num_epochs`` shuffles of the T·E transitions into ``num_minibatches``
        minibatches each, stacked [epochs · minibatches, N, ...] in the order they are
        stepped; advantages and λ-return targets from the values before the update."""
        del meta_params  # nothing is meta-learned
        num_steps, num_envs = rollout.actions.shape
        n = num_steps * num_envs
        if n % self.num_minibatches:
            raise ValueError(f"{n} transitions do not split into {self.num_minibatches} minibatches")
        values = agent.apply(agent_params, rollout.obs).value  # [T+1, E]
        adv, targets = gae(rollout.rewards, values, rollout.dones, self.gamma, self.gae_lambda)
        flat = lambda x: x.reshape((n,) + x.shape[2:])  # noqa: E731  [T, E, ...] -> [T·E, ...]
        data = tuple(map(flat, (rollout.obs[:-1], rollout.actions, rollout.log_probs, adv, targets)))
        orders = jax.vmap(lambda k: jax.random.permutation(k, n))(jax.random.split(key, self.num_epochs))
        shape = (self.num_epochs * self.num_minibatches, n // self.num_minibatches)
        return jax.tree.map(lambda x: x[orders.reshape(-1)].reshape(shape + x.shape[1:]), data)

    def loss(self, agent_params, agent, batch):
        obs, actions, old_log_probs, adv, targets = batch  # each [N, ...]
        out = agent.apply(agent_params, obs)
        if self.normalise_advantages:
            adv = normalise(adv)
        log_probs = log_prob(out.logits, actions)
        ratio = jnp.exp(log_probs - old_log_probs)
        clipped = jnp.clip(ratio, 1.0 - self.clip_eps, 1.0 + self.clip_eps)
        pg_loss = -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))
        value_loss = jnp.mean(jnp.square(targets - out.value))
        ent = jnp.mean(entropy(out.logits))
        total = pg_loss + self.value_coef * value_loss - self.entropy_coef * ent
        clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > self.clip_eps).astype(jnp.float32))
        return total, {"loss": total, "pg_loss": pg_loss, "value_loss": value_loss, "entropy": ent, "clip_frac": clip_frac}
