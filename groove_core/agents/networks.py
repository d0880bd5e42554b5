"""Agent networks. Each maps an observation to policy logits, the n-dim bootstrap
vector y (logits of a categorical; LPG's prediction target) and a value estimate
(used by the hand-designed algorithms and by the meta-objective's critic).

An agent is three separate networks, ``policy``, ``y`` and ``value`` (three tables for
tabular agents; for MLP and CNN agents each has its own torso), as in the public code,
where actor and critic share nothing. Update rules give each network its own optimiser
step and gradient clip (`rules.optim`). Separate torsos cost up to 3× the forward
passes of one shared torso; they keep one network's updates (LPG's y targets, the
critic's regression) from moving another's features.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

Y_DIM = 8  # n, the size of LPG's categorical bootstrap vector


@struct.dataclass
class AgentOutput:
    logits: jax.Array  # [..., num_actions]
    y: jax.Array  # [..., Y_DIM] logits of y
    value: jax.Array  # [...]


class TabularAgent(nn.Module):
    """A lookup table: one row of policy logits, y logits and a value per state, no bias.

    Observations are integer state indices, never one-hots.
    """

    num_states: int
    num_actions: int
    y_dim: int = Y_DIM

    @nn.compact
    def __call__(self, obs: jax.Array) -> AgentOutput:
        # Zero-initialised: a fresh agent is the uniform policy with a uniform y, as in
        # the reference's tabular agents.
        policy = self.param("policy", nn.initializers.zeros, (self.num_states, self.num_actions))
        y = self.param("y", nn.initializers.zeros, (self.num_states, self.y_dim))
        value = self.param("value", nn.initializers.zeros, (self.num_states,))
        return AgentOutput(logits=policy[obs], y=y[obs], value=value[obs])


class _MLPTower(nn.Module):
    hidden: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out, name="head")(x)


class MLPAgent(nn.Module):
    """Three D(64)-D(64) networks with linear outputs: policy, y, value (MinAtar, Grid-World features)."""

    num_actions: int
    obs_ndim: int = 1  # trailing observation dims to flatten (MinAtar: 3)
    hidden: tuple[int, ...] = (64, 64)
    y_dim: int = Y_DIM

    @nn.compact
    def __call__(self, obs: jax.Array) -> AgentOutput:
        x = obs.reshape(obs.shape[: obs.ndim - self.obs_ndim] + (-1,)).astype(jnp.float32)
        return AgentOutput(
            logits=_MLPTower(self.hidden, self.num_actions, name="policy")(x),
            y=_MLPTower(self.hidden, self.y_dim, name="y")(x),
            value=_MLPTower(self.hidden, 1, name="value")(x)[..., 0],
        )


class _NatureTower(nn.Module):
    out: int

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Conv(32, (8, 8), strides=(4, 4), padding="VALID")(x))
        x = nn.relu(nn.Conv(64, (4, 4), strides=(2, 2), padding="VALID")(x))
        x = nn.relu(nn.Conv(64, (3, 3), strides=(1, 1), padding="VALID")(x))
        x = nn.relu(nn.Dense(512)(x.reshape(x.shape[0], -1)))
        return nn.Dense(self.out, name="head")(x)


class NatureCNNAgent(nn.Module):
    """Three C(32, 8, 4)-C(64, 4, 2)-C(64, 3, 1)-D(512) networks, the Nature DQN torso
    (Atari, 84×84×4): policy, y, value."""

    num_actions: int
    y_dim: int = Y_DIM

    @nn.compact
    def __call__(self, obs: jax.Array) -> AgentOutput:
        batch = obs.shape[:-3]
        x = obs.reshape((-1,) + obs.shape[-3:]).astype(jnp.float32) / 255.0
        out = AgentOutput(
            logits=_NatureTower(self.num_actions, name="policy")(x),
            y=_NatureTower(self.y_dim, name="y")(x),
            value=_NatureTower(1, name="value")(x)[..., 0],
        )
        return jax.tree.map(lambda a: a.reshape(batch + a.shape[1:]), out)


def make_agent(kind: str, env) -> nn.Module:
    """The agent network for ``kind`` in {tabular, mlp, cnn} on environment ``env``."""
    if kind == "tabular":
        if env.num_tabular_states is None:
            raise ValueError("a tabular agent needs an environment with tabular observations")
        return TabularAgent(num_states=env.num_tabular_states, num_actions=env.num_actions)
    if kind == "mlp":
        return MLPAgent(num_actions=env.num_actions, obs_ndim=len(env.observation_shape))
    if kind == "cnn":
        return NatureCNNAgent(num_actions=env.num_actions)
    raise ValueError(f"unknown agent {kind!r}; choose from tabular, mlp, cnn")
