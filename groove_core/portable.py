"""A learned update rule as one portable file, and training agents with it anywhere.

    export_eta(path, rule, eta, source={...})     write η and the rule's settings
    rule, eta = load_eta(path)                     needs only groove_core (JAX + flax)
    trained = train_agent(env, rule, eta, num_updates=1000)

File format (version 1), readable with ``head -2``::

    GROOVE-ETA 1\\n
    {"format": "groove-eta", "version": 1, "rule": {LPGRule fields}, "source": {...},
     "num_bytes": N, "checksum": "<blake2b of the payload>"}\\n
    <N bytes: flax msgpack of η's parameter tree>

The rule's fields fix the LPG network's architecture (so η's structure) and the agent
update (α_y, step sizes, clip, γ); ``source`` records where η came from (run id,
meta-step, meta-training seed, method), for reports only.

`train_agent` accepts three kinds of environment:

- a groove_core environment (`envs.base.Environment`: gridworld, MinAtar) — the whole
  lifetime runs inside one jit, as in meta-testing;
- a gymnax environment — wrapped by `envs.gymnax_env.GymnaxEnv`, then as above;
- a gymnasium environment (an id, a constructor, or an instance's ``spec``) — ``num_envs``
  copies step on the host in a `gymnasium.vector.SyncVectorEnv`; the policy and the
  update are jitted (the same loop as `envs.atari.train_on_atari`).

Tabular agents (discrete observations) use the rule as meta-trained (SGD); networks use
Adam 5e-4 on every head, as the paper's MinAtar and Atari agents do (`suites.rule_for`).

gymnasium is imported by the functions that step it, so that `load_eta` works without it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from groove_core.agents.networks import MLPAgent, TabularAgent, make_agent
from groove_core.envs.gymnax_env import GymnaxEnv
from groove_core.evaluation.suites import curve_points, rule_for
from groove_core.evaluation.train import Trainer
from groove_core.host_loop import ReturnTracker, train_on_host
from groove_core.lpg.network import init_lpg
from groove_core.lpg.rule import LPGRule

MAGIC = b"GROOVE-ETA 1\n"
FORMAT_VERSION = 1


# -- the file --------------------------------------------------------------------------


def rule_fields(rule: LPGRule) -> dict:
    return dataclasses.asdict(rule)


def export_eta(path: str | Path, rule: LPGRule, eta, source: dict | None = None) -> Path:
    """Write ``eta`` (the LPG network's parameters) and ``rule``'s settings to ``path``."""
    check_eta(rule, eta)
    payload = serialization.msgpack_serialize(serialization.to_state_dict(jax.device_get(eta)))
    header = {
        "format": "groove-eta",
        "version": FORMAT_VERSION,
        "rule": rule_fields(rule),
        "source": dict(source or {}),
        "num_bytes": len(payload),
        "checksum": hashlib.blake2b(payload, digest_size=16).hexdigest(),
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(MAGIC + json.dumps(header).encode() + b"\n" + payload)
    tmp.replace(path)
    return path


def read_eta_file(path: str | Path) -> tuple[dict, bytes]:
    """``(header, payload)``; ValueError if the file is not an intact η file."""
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"{path} is not a groove η file (expected it to start with {MAGIC!r})")
    end = data.find(b"\n", len(MAGIC))
    try:
        header = json.loads(data[len(MAGIC) : end])
    except ValueError:
        raise ValueError(f"{path}: unreadable header") from None
    payload = data[end + 1 :]
    if header.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: η file version {header.get('version')!r}, this groove reads {FORMAT_VERSION}")
    if len(payload) != header.get("num_bytes") or hashlib.blake2b(payload, digest_size=16).hexdigest() != header.get("checksum"):
        raise ValueError(f"{path}: η payload is truncated or damaged (checksum mismatch)")
    return header, payload


def load_eta(path: str | Path) -> tuple[LPGRule, Any]:
    """``(rule, eta)`` from an exported file; η's structure and shapes are checked against
    the network the rule describes."""
    header, payload = read_eta_file(path)
    try:
        rule = LPGRule(**header["rule"])
    except TypeError as e:
        raise ValueError(f"{path}: rule settings do not match this groove's LPGRule ({e})") from None
    template = init_lpg(jax.random.PRNGKey(0), rule)
    try:
        eta = serialization.from_state_dict(template, serialization.msgpack_restore(payload))
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: η does not fit the rule's network ({e})") from None
    eta = jax.tree.map(jnp.asarray, eta)
    check_eta(rule, eta, what=str(path))
    return rule, eta


def check_eta(rule: LPGRule, eta, what: str = "η") -> None:
    """ValueError unless ``eta`` has exactly the structure and shapes of ``rule``'s network."""
    want = jax.eval_shape(lambda: init_lpg(jax.random.PRNGKey(0), rule))
    if jax.tree.structure(want) != jax.tree.structure(eta):
        raise ValueError(f"{what}: parameter tree does not match the rule's LPG network")
    for w, e in zip(jax.tree.leaves(want), jax.tree.leaves(eta)):
        if tuple(w.shape) != tuple(np.shape(e)):
            raise ValueError(f"{what}: parameter of shape {tuple(np.shape(e))}, the rule's network needs {tuple(w.shape)}")


def untrained_eta(rule: LPGRule, seed: int):
    """The η a meta-training run with ``seed`` starts from (`MetaTrainer.init`'s draw):
    the baseline a trained η must beat."""
    k_eta = jax.random.split(jax.random.PRNGKey(seed), 5)[0]
    return init_lpg(k_eta, rule)


# -- environments ----------------------------------------------------------------------


def _is_groove_env(env) -> bool:
    return all(hasattr(env, a) for a in ("observe", "max_episode_steps", "num_tabular_states"))


def _is_gymnax_env(env) -> bool:
    return hasattr(env, "step_env") and hasattr(env, "default_params")


def default_agent(env):
    """Tabular for tabular observations, else an MLP D(64)-D(64) over the flattened ones."""
    return make_agent("tabular" if env.num_tabular_states is not None else "mlp", env)


def rule_for_agent(rule: LPGRule, agent) -> LPGRule:
    return rule if isinstance(agent, TabularAgent) else rule_for("minatar", rule)


# -- training --------------------------------------------------------------------------


@dataclasses.dataclass
class TrainedAgent:
    agent: Any  # the flax module
    params: Any
    final_return: float  # JAX envs: V(π) over evaluation episodes; gymnasium: NaN
    episode_returns: np.ndarray  # gymnasium: every training episode's return, in order; JAX: empty
    curve: np.ndarray  # mean training-episode return per chunk of the lifetime (NaN: none ended)

    def act(self, key, obs):
        """Sampled actions of the trained policy for a batch of observations."""
        return jax.random.categorical(key, self.agent.apply(self.params, jnp.asarray(obs)).logits)


def train_agent(env, rule: LPGRule, eta, *, num_updates: int, seed: int = 0, num_envs: int = 16,
                rollout_len: int = 20, env_params=None, agent=None, eval_episodes: int = 16,
                adapt_rule: bool = True) -> TrainedAgent:
    """Train one fresh agent on ``env`` with the learned rule for ``num_updates`` updates,
    each from ``rollout_len`` steps in each of ``num_envs`` parallel envs.

    ``adapt_rule`` gives non-tabular agents Adam 5e-4 (see the module docstring); pass
    False to use ``rule`` exactly as given.
    """
    if num_updates < 1 or num_envs < 1 or rollout_len < 1:
        raise ValueError("num_updates, num_envs and rollout_len must be >= 1")
    if _is_gymnax_env(env):
        env = GymnaxEnv(env)
    if _is_groove_env(env):
        return _train_jax(env, rule, eta, num_updates, seed, num_envs, rollout_len, env_params, agent,
                          eval_episodes, adapt_rule)
    return train_on_gymnasium(env, rule, eta, num_updates=num_updates, seed=seed, num_envs=num_envs,
                              rollout_len=rollout_len, agent=agent, adapt_rule=adapt_rule)


def _train_jax(env, rule, eta, num_updates, seed, num_envs, rollout_len, env_params, agent, eval_episodes, adapt):
    if env_params is None:
        env_params = getattr(env, "default_params", None)
    if env_params is None:
        raise ValueError("this environment has no default params: pass env_params (e.g. a Grid-World level)")
    agent = agent or default_agent(env)
    rule = rule_for_agent(rule, agent) if adapt else rule
    trainer = Trainer(env, agent, rule, num_updates=num_updates, num_envs=num_envs, rollout_len=rollout_len,
                      num_eval_episodes=eval_episodes, num_curve_points=min(20, num_updates))

    @jax.jit
    def run(key, params, eta):
        state = trainer.advance(trainer.init(key, params), params, eta)
        return state.agent_params, trainer.finish(state, params)

    params, result = run(jax.random.PRNGKey(seed), env_params, eta)
    return TrainedAgent(agent, params, float(result.final_return), np.zeros(0, np.float32), np.asarray(result.curve))


def _make_vector_env(env, num_envs: int, seed: int):
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    if isinstance(env, str):
        make: Callable = lambda: gym.make(env)  # noqa: E731
    elif callable(env) and not isinstance(env, gym.Env):
        make = env
    elif isinstance(env, gym.Env) and env.spec is not None:
        make = lambda: gym.make(env.spec)  # noqa: E731
    else:
        raise ValueError("pass a gymnasium id, a function making the env, or an env made by gymnasium.make")
    # SAME_STEP: the step that ends an episode returns the next one's first observation,
    # the `Rollout` convention (obs[t+1] is a reset where dones[t]).
    venv = SyncVectorEnv([make] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
    obs, _ = venv.reset(seed=seed)
    return venv, obs


def _gym_agent(venv):
    import gymnasium as gym

    obs_space, act_space = venv.single_observation_space, venv.single_action_space
    if not isinstance(act_space, gym.spaces.Discrete):
        raise ValueError(f"the learned rule needs a discrete action space, got {act_space}")
    if isinstance(obs_space, gym.spaces.Discrete):
        return TabularAgent(num_states=int(obs_space.n), num_actions=int(act_space.n))
    if isinstance(obs_space, gym.spaces.Box):
        return MLPAgent(num_actions=int(act_space.n), obs_ndim=len(obs_space.shape))
    raise ValueError(f"no default agent for observations {obs_space}; pass agent=")


class _GymnasiumVec:
    """A gymnasium vector env as the shared host loop steps it (`host_loop`)."""

    def __init__(self, venv):
        self.venv, self.num_envs = venv, venv.num_envs
        self._returns = ReturnTracker(venv.num_envs)

    def step(self, actions):
        obs, reward, terminated, truncated, _ = self.venv.step(actions)
        done = np.logical_or(terminated, truncated)
        return obs, np.asarray(reward, np.float32), done, self._returns.add(reward, done)


def train_on_gymnasium(env, rule: LPGRule, eta, *, num_updates: int, seed: int = 0, num_envs: int = 16,
                       rollout_len: int = 20, agent=None, adapt_rule: bool = True) -> TrainedAgent:
    """The host loop for a gymnasium environment (see `train_agent`)."""
    venv, obs = _make_vector_env(env, num_envs, seed)
    try:
        agent = agent or _gym_agent(venv)
        rule = rule_for_agent(rule, agent) if adapt_rule else rule
        out = train_on_host(_GymnasiumVec(venv), obs, agent, rule, eta, jax.random.PRNGKey(seed),
                            num_updates=num_updates, rollout_len=rollout_len)
    finally:
        venv.close()
    return TrainedAgent(agent, out["agent_params"], float("nan"), out["returns"],
                        curve_points(out["curve"], min(20, num_updates)))
