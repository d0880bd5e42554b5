"""Procedurally generated perfect mazes: harder Grid-Worlds than the random distribution.

A ``size``×``size`` grid (odd size, 13 by default, the largest a level holds) whose odd
cells are carved into a perfect maze by a randomised depth-first search: every free cell
is reachable from every other by exactly one path, so shortest paths are long and
winding, which uniformly drawn walls almost never make. Then 1–3 objects with rewards
U[0, 1], ε_term log-uniform [0.01, 1] and ε_respawn log-uniform [0.001, 0.1], episodes of
100–250 steps and an agent lifetime of 1000 updates. A maze is a fixed function of its
seed (numpy's generator), built on the host: these are evaluation levels, never drawn in
a jitted loop.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from groove_core.envs.gridworld import MAX_CELLS, MAX_OBJECTS, MAX_SIZE, Level

MAZE_LIFETIME = 1000  # agent updates


def carve(size: int, rng: np.random.Generator) -> np.ndarray:
    """bool [size, size] walls of a perfect maze over the odd cells (depth-first search)."""
    if size % 2 == 0 or size < 3:
        raise ValueError(f"a maze needs an odd size >= 3, got {size}")
    walls = np.ones((size, size), bool)
    start = (1, 1)
    walls[start] = False
    stack = [start]
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc, dr, dc) for dr, dc in ((0, 2), (0, -2), (2, 0), (-2, 0))
                   if 0 < r + dr < size and 0 < c + dc < size and walls[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        nr, nc, dr, dc = options[rng.integers(len(options))]
        walls[r + dr // 2, c + dc // 2] = False
        walls[nr, nc] = False
        stack.append((nr, nc))
    return walls


def _log_uniform(rng, lo, hi, n):
    return np.exp(math.log(lo) + rng.random(n) * (math.log(hi) - math.log(lo)))


def maze_level(seed: int, size: int = MAX_SIZE, generator: int = 0) -> Level:
    """The maze of ``seed`` in the set of ``generator`` (0: the first campaign's 13×13 set,
    whose draws stay as they were; any other generator or size draws from a stream of its
    own, so a set never shares a maze with another)."""
    entropy = [0x3A2E, seed] if (generator, size) == (0, MAX_SIZE) else [0x3A2E, seed, generator, size]
    rng = np.random.default_rng(np.random.SeedSequence(entropy))
    grid = carve(size, rng)
    padded = np.ones((MAX_SIZE, MAX_SIZE), bool)
    padded[:size, :size] = grid
    free = np.flatnonzero(~padded.reshape(-1))
    n_obj = int(rng.integers(1, 4))
    cells = rng.choice(free, n_obj + 1, replace=False)
    pad = MAX_OBJECTS - n_obj
    col = lambda x: np.concatenate([np.asarray(x, np.float32), np.zeros(pad, np.float32)])  # noqa: E731
    walls = np.zeros(MAX_CELLS, bool)
    walls[:] = padded.reshape(-1)
    return Level(
        height=jnp.int32(size),
        width=jnp.int32(size),
        walls=jnp.asarray(walls),
        start=jnp.int32(cells[0]),
        obj_cell=jnp.asarray(np.concatenate([cells[1:], np.zeros(pad, np.int64)]), jnp.int32),
        obj_valid=jnp.arange(MAX_OBJECTS) < n_obj,
        obj_reward=jnp.asarray(col(rng.random(n_obj))),
        obj_p_terminate=jnp.asarray(col(_log_uniform(rng, 0.01, 1.0, n_obj))),
        obj_p_respawn=jnp.asarray(col(_log_uniform(rng, 0.001, 0.1, n_obj))),
        max_steps=jnp.int32(int(rng.integers(100, 251))),
        lifetime=jnp.int32(MAZE_LIFETIME),
    )


# -- evaluation-only variants: one axis of a maze changed at a time --------------------------

# The `cpu` preset's longest training lifetime (its lifetime_range is [50, 150] updates):
# a maze at this budget asks for no more learning than training ever did.
TRAINING_LIFETIME = 150


def open_level(level: Level) -> Level:
    """The maze's grid with its walls taken out: the same size, start, objects, rewards,
    episode length and lifetime on an open grid (cells outside the grid stay walls)."""
    size = int(level.height)
    walls = np.ones((MAX_SIZE, MAX_SIZE), bool)
    walls[:size, :size] = False
    return level.replace(walls=jnp.asarray(walls.reshape(-1)))


def with_lifetime(level: Level, lifetime: int) -> Level:
    return level.replace(lifetime=jnp.int32(lifetime))
