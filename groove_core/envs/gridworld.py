"""The generalised tabular Grid-World of the LPG paper, as pure JAX.

A level φ is a `Level` pytree of fixed-shape arrays, padded to the largest grid
(13×13) and object count (8), so a batch of *different* levels runs under one
`vmap`. Cells are flat indices into the padded grid: ``cell = row * MAX_SIZE + col``.

Dynamics of one step (the DP in `optimal.py` follows exactly this order):
  1. move: up/down/left/right/stay; edges of the level's grid and walls block;
  2. collect: if a present object occupies the agent's cell it is removed, its
     reward is paid, and the episode terminates with its ``p_terminate``;
  3. respawn: every absent object (including one collected this step) reappears
     independently with its ``p_respawn``;
  4. time: the episode is truncated after ``max_steps`` steps.
Collection is by occupancy, so staying on a cell where an object respawned collects it
again on the next step (an object with p_respawn = 1 behaves like lava).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from groove_core.envs.base import AutoResetEnv

MAX_SIZE = 13
MAX_CELLS = MAX_SIZE * MAX_SIZE
MAX_OBJECTS = 8
NUM_MASKS = 1 << MAX_OBJECTS
NUM_ACTIONS = 5
NUM_TABULAR_STATES = MAX_CELLS * NUM_MASKS
# Non-tabular observation: agent, wall and signed-reward object planes over the padded grid.
NUM_OBS_FEATURES = 3 * MAX_CELLS

# up, down, left, right, stay as (d_row, d_col)
_MOVES = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], dtype=jnp.int32)


@struct.dataclass
class Level:
    """Free parameters φ of one level (add a leading axis for a batch)."""

    height: jax.Array  # int32 []
    width: jax.Array  # int32 []
    walls: jax.Array  # bool [MAX_CELLS]
    start: jax.Array  # int32 [] cell
    obj_cell: jax.Array  # int32 [MAX_OBJECTS]
    obj_valid: jax.Array  # bool [MAX_OBJECTS]; padding objects are never present
    obj_reward: jax.Array  # float32 [MAX_OBJECTS]
    obj_p_terminate: jax.Array  # float32 [MAX_OBJECTS]
    obj_p_respawn: jax.Array  # float32 [MAX_OBJECTS]
    max_steps: jax.Array  # int32 [] maximum episode length
    lifetime: jax.Array  # int32 [] agent lifetime, in agent updates


@struct.dataclass
class EnvState:
    cell: jax.Array  # int32 []
    present: jax.Array  # bool [MAX_OBJECTS]
    t: jax.Array  # int32 [] steps taken in this episode
    episode_return: jax.Array  # float32 [] running undiscounted return


def num_objects(level: Level) -> jax.Array:
    return jnp.sum(level.obj_valid.astype(jnp.int32), axis=-1)


def _full_mask(level: Level) -> jax.Array:
    return level.obj_valid


def reset(key: jax.Array, level: Level) -> EnvState:
    """Start of an episode: agent on the start cell, every object present.

    The key is unused (starts are deterministic) but kept for the common env API.
    """
    del key
    return EnvState(
        cell=level.start.astype(jnp.int32),
        present=_full_mask(level),
        t=jnp.zeros((), jnp.int32),
        episode_return=jnp.zeros((), jnp.float32),
    )


def move(cell: jax.Array, action: jax.Array, level: Level) -> jax.Array:
    """Deterministic move; blocked by the level's edges and walls."""
    row, col = cell // MAX_SIZE, cell % MAX_SIZE
    d = _MOVES[action]
    nrow, ncol = row + d[0], col + d[1]
    inside = (nrow >= 0) & (nrow < level.height) & (ncol >= 0) & (ncol < level.width)
    ncell = jnp.where(inside, nrow * MAX_SIZE + ncol, cell)
    return jnp.where(level.walls[ncell], cell, ncell)


def step_env(key: jax.Array, state: EnvState, action: jax.Array, level: Level):
    """One transition, no reset: ``(state, reward, terminated, truncated)``."""
    # One draw for termination and the respawns: fewer PRNG hashes than split + two draws.
    u = jax.random.uniform(key, (MAX_OBJECTS + 1,))
    cell = move(state.cell, action, level)
    here = (level.obj_cell == cell) & state.present  # [MAX_OBJECTS]; at most one
    collected = jnp.any(here)
    reward = jnp.sum(jnp.where(here, level.obj_reward, 0.0))
    p_term = jnp.sum(jnp.where(here, level.obj_p_terminate, 0.0))
    terminated = collected & (u[0] < p_term)
    present = state.present & ~here
    respawn = u[1:] < level.obj_p_respawn
    present = present | (respawn & level.obj_valid)
    t = state.t + 1
    return state.replace(cell=cell, present=present, t=t), reward, terminated, t >= level.max_steps


def step(key: jax.Array, state: EnvState, action: jax.Array, level: Level):
    """One transition with automatic reset (`envs.base.AutoResetEnv.step`).

    Returns ``(next_state, reward, done, info)`` where ``info`` holds the finished
    episode's return (valid where ``done``) and whether it ended by termination
    (as opposed to the time limit), which bootstrapping needs.
    """
    return _TABULAR.step(key, state, action, level)


def mask_index(present: jax.Array) -> jax.Array:
    """Objects-present bitmask as an integer in [0, 2**MAX_OBJECTS)."""
    bits = jnp.left_shift(1, jnp.arange(MAX_OBJECTS, dtype=jnp.int32))
    return jnp.sum(jnp.where(present, bits, 0), axis=-1)


def observe_tabular(state: EnvState, level: Level, table_size: int = MAX_SIZE, table_objects: int = MAX_OBJECTS):
    """Integer index of (cell, objects-present): a row of a lookup table, never a one-hot.

    The table covers a ``table_size``² grid and the first ``table_objects`` objects; the
    defaults cover every level, smaller values shrink tables for small level spaces.
    """
    del level
    row, col = state.cell // MAX_SIZE, state.cell % MAX_SIZE
    mask = mask_index(state.present) & ((1 << table_objects) - 1)
    return (row * table_size + col) * (1 << table_objects) + mask


def observe_features(state: EnvState, level: Level) -> jax.Array:
    """Flat float planes for MLP agents: agent position, walls, present objects' rewards."""
    agent = jax.nn.one_hot(state.cell, MAX_CELLS)
    walls = level.walls.astype(jnp.float32)
    rewards = jnp.where(state.present & level.obj_valid, level.obj_reward, 0.0)
    objects = jnp.zeros(MAX_CELLS).at[level.obj_cell].add(rewards)
    return jnp.concatenate([agent, walls, objects])


@dataclasses.dataclass(frozen=True)
class GridWorld(AutoResetEnv):
    """Grid-World behind the common `Environment` interface; ``params`` is a `Level`.

    ``observation`` picks the tabular index (lookup-table agents) or the feature planes
    (MLP agents).
    """

    observation: str = "tabular"
    num_actions: int = NUM_ACTIONS
    # Tabular agents need one table row per (cell, objects-present) state that can occur;
    # a level space of small grids with few objects needs far fewer than the padded
    # 13×13×2⁸. Levels must fit: height, width <= table_size, objects <= table_objects.
    table_size: int = MAX_SIZE
    table_objects: int = MAX_OBJECTS

    def __post_init__(self):
        if self.observation not in ("tabular", "features"):
            raise ValueError(f"observation must be tabular or features, got {self.observation!r}")
        if not (1 <= self.table_size <= MAX_SIZE and 0 <= self.table_objects <= MAX_OBJECTS):
            raise ValueError(f"table_size must be in [1, {MAX_SIZE}] and table_objects in [0, {MAX_OBJECTS}]")

    @property
    def tabular(self) -> bool:
        return self.observation == "tabular"

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return () if self.tabular else (NUM_OBS_FEATURES,)

    @property
    def observation_dtype(self):
        return jnp.int32 if self.tabular else jnp.float32

    @property
    def num_tabular_states(self) -> int | None:
        return self.table_size**2 * (1 << self.table_objects) if self.tabular else None

    def step_keys(self, key):
        # The reset is deterministic: the transition's one draw is the step's only one.
        return key, key

    def reset_env(self, key, params):
        return reset(key, params)

    def step_env(self, key, state, action, params):
        return step_env(key, state, action, params)

    def observe(self, state, params):
        if self.tabular:
            return observe_tabular(state, params, self.table_size, self.table_objects)
        return observe_features(state, params)

    def max_episode_steps(self, params):
        return params.max_steps


_TABULAR = GridWorld()
