"""Where levels come from: the random level distribution and the paper's handcrafted five.

Both are pure and jit-able given a key. As in the public code, the random distribution's
walls are ``wall_cells`` cells drawn without replacement over the padded
``max_size``×``max_size`` grid, and a wall that falls outside the level's own grid has no
effect: wall density does not depend on the size (a g×g level holds about
``wall_cells``·g²/``max_size``² walls). The start and the objects take distinct free cells;
unlike the public code, objects are drawn only among the cells the start can reach, so
no object is unreachable (and no level's DP optimum counts a reward no agent can get).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.envs.gridworld import MAX_CELLS, MAX_OBJECTS, MAX_SIZE, GridWorld, Level


@dataclasses.dataclass(frozen=True)
class LevelDistribution:
    """Ranges of the random level distribution (the public code's defaults).

    Integer ranges are inclusive. Log-uniform draws are used where the reference does,
    so that rare long episodes and near-deterministic objects both appear.
    """

    min_size: int = 4
    max_size: int = 10
    wall_cells: int = 15  # cells drawn over the padded max_size × max_size grid
    min_objects: int = 1
    max_objects: int = 5
    p_terminate_range: tuple[float, float] = (0.01, 1.0)  # log-uniform
    p_respawn_range: tuple[float, float] = (0.001, 0.1)  # log-uniform
    max_steps_range: tuple[int, int] = (20, 750)  # log-uniform, rounded
    lifetime_range: tuple[int, int] = (250, 2500)  # uniform, agent updates

    def validate(self) -> None:
        """Raise ValueError naming the first impossible field."""
        if not 2 <= self.min_size <= self.max_size <= MAX_SIZE:
            raise ValueError(f"grid size range must satisfy 2 <= min_size <= max_size <= {MAX_SIZE}")
        if not 1 <= self.min_objects <= self.max_objects <= MAX_OBJECTS:
            raise ValueError(f"object range must satisfy 1 <= min_objects <= max_objects <= {MAX_OBJECTS}")
        if not 0 <= self.wall_cells <= self.max_size**2:
            raise ValueError(f"wall_cells must be in [0, max_size**2 = {self.max_size**2}]")
        if self.min_size**2 < self.max_objects + 1:
            raise ValueError("smallest grid cannot hold max_objects objects and a start cell")
        for name in ("p_terminate_range", "p_respawn_range"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi <= 1.0:
                raise ValueError(f"{name} must satisfy 0 < low <= high <= 1")
        lo, hi = self.max_steps_range
        if not 1 <= lo <= hi:
            raise ValueError("max_steps_range must satisfy 1 <= low <= high")
        lo, hi = self.lifetime_range
        if not 1 <= lo <= hi:
            raise ValueError("lifetime_range must satisfy 1 <= low <= high")


def _log_uniform(key, shape, lo, hi):
    u = jax.random.uniform(key, shape)
    return jnp.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))


def _distinct_cells(key, height, width):
    """A random ordering of the in-grid cells; out-of-grid cells sort last."""
    rows = jnp.arange(MAX_CELLS) // MAX_SIZE
    cols = jnp.arange(MAX_CELLS) % MAX_SIZE
    inside = (rows < height) & (cols < width)
    keys = jnp.where(inside, jax.random.uniform(key, (MAX_CELLS,)), 2.0)
    return jnp.argsort(keys).astype(jnp.int32)


def reachable(walls, start, height, width) -> jax.Array:
    """bool [MAX_CELLS]: the in-grid cells the start can reach (4-neighbour moves, walls
    and edges block). A flood fill to its fixed point; jit-able."""
    rows = jnp.arange(MAX_CELLS) // MAX_SIZE
    cols = jnp.arange(MAX_CELLS) % MAX_SIZE
    free = (rows < height) & (cols < width) & ~walls
    grid = lambda a: a.reshape(MAX_SIZE, MAX_SIZE)  # noqa: E731

    def grow(r):
        g = grid(r)
        pad = jnp.pad(g, 1)
        near = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
        return (g | near).reshape(-1) & free

    def cond(c):
        return jnp.any(c[0] != c[1])

    seed = (jnp.arange(MAX_CELLS) == start) & free
    return jax.lax.while_loop(cond, lambda c: (c[1], grow(c[1])), (jnp.zeros_like(seed), seed))[1]


def _random_walls(key, dist: LevelDistribution, size) -> jax.Array:
    """``wall_cells`` cells of the padded max_size × max_size grid, kept where inside the
    level's own size × size grid; bool [MAX_CELLS]."""
    m = dist.max_size
    picked = jax.random.permutation(key, m * m)[: dist.wall_cells]
    rows, cols = picked // m, picked % m
    inside = (rows < size) & (cols < size)
    return jnp.zeros(MAX_CELLS, bool).at[jnp.where(inside, rows * MAX_SIZE + cols, MAX_CELLS)].set(True, mode="drop")


def _first_true(order, mask, n):
    """The first ``n`` entries of ``order`` whose cell is in ``mask`` (int [n])."""
    ranked = jnp.argsort(~mask[order], stable=True)  # cells in the mask first, in order
    return order[ranked[:n]]


def sample_level(key: jax.Array, dist: LevelDistribution = LevelDistribution()) -> Level:
    """One level from the random distribution (vmap over keys for a batch)."""
    ks = jax.random.split(key, 9)
    size = jax.random.randint(ks[0], (), dist.min_size, dist.max_size + 1)
    walls = _random_walls(ks[1], dist, size)
    n_obj = jax.random.randint(ks[2], (), dist.min_objects, dist.max_objects + 1)
    order = _distinct_cells(ks[3], size, size)
    rows, cols = jnp.arange(MAX_CELLS) // MAX_SIZE, jnp.arange(MAX_CELLS) % MAX_SIZE
    free = (rows < size) & (cols < size) & ~walls
    # The start is the free cell whose reachable region is largest among a few candidate
    # draws (the first candidate unless walls cut it off from room for the objects).
    candidates = _first_true(order, free, 4)
    regions = jax.vmap(lambda c: reachable(walls, c, size, size))(candidates)
    room = jnp.sum(regions, axis=1) - 1
    best = jnp.argmax(jnp.where(room >= n_obj, MAX_CELLS - jnp.arange(4), room - MAX_CELLS))
    start, region = candidates[best], regions[best]
    # Objects at distinct reachable cells other than the start; fewer if the region is small.
    n_obj = jnp.clip(jnp.minimum(n_obj, room[best]), 1, MAX_OBJECTS)
    obj_cell = _first_true(order, region & (jnp.arange(MAX_CELLS) != start), MAX_OBJECTS)
    obj_valid = jnp.arange(MAX_OBJECTS) < n_obj
    reward = jax.random.uniform(ks[4], (MAX_OBJECTS,), minval=-1.0, maxval=1.0)
    reward = reward.at[0].set(jnp.abs(reward[0]))  # the first object is rewarding, U[0, 1]
    p_term = _log_uniform(ks[5], (MAX_OBJECTS,), *dist.p_terminate_range)
    p_respawn = _log_uniform(ks[6], (MAX_OBJECTS,), *dist.p_respawn_range)
    max_steps = jnp.round(_log_uniform(ks[7], (), *dist.max_steps_range)).astype(jnp.int32)
    lo, hi = dist.lifetime_range
    lifetime = jax.random.randint(ks[8], (), lo, hi + 1)
    zero = jnp.zeros(MAX_OBJECTS, jnp.float32)
    return Level(
        height=size.astype(jnp.int32),
        width=size.astype(jnp.int32),
        walls=walls,
        start=start.astype(jnp.int32),
        obj_cell=jnp.where(obj_valid, obj_cell, 0).astype(jnp.int32),
        obj_valid=obj_valid,
        obj_reward=jnp.where(obj_valid, reward, zero),
        obj_p_terminate=jnp.where(obj_valid, p_term, zero),
        obj_p_respawn=jnp.where(obj_valid, p_respawn, zero),
        max_steps=jnp.maximum(max_steps, 1),
        lifetime=lifetime.astype(jnp.int32),
    )


# name: (size, [(reward, p_terminate, p_respawn), ...], max_steps). The paper's appendix.
HANDCRAFTED_SPECS: dict[str, tuple[int, list[tuple[float, float, float]], int]] = {
    "dense": (11, [(1.0, 0.0, 0.05)] * 2 + [(-1.0, 0.5, 0.1), (-1.0, 0.0, 0.5)], 500),
    "sparse": (13, [(1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)], 50),
    "long": (11, [(1.0, 0.0, 0.01)] * 2 + [(-1.0, 0.5, 1.0)] * 2, 1000),
    "longer": (9, [(1.0, 0.1, 0.01)] * 2 + [(-1.0, 0.8, 1.0)] * 5, 2000),
    "long_dense": (11, [(1.0, 0.0, 0.005)] * 4, 2000),
}
HANDCRAFTED_LIFETIME = 2500  # agent updates, the paper's Grid-World "train steps"


def _handcrafted_walls(name: str, size: int) -> np.ndarray:
    """The public code's walls (its level configs, after the LPG paper's pictures), as
    (row, col) cells: Longer Horizon's column 4 with gaps at rows 1 and 7; Long Dense's
    four rooms, column 5 open at rows 0 and 7, row 4 open at columns 2 and 8 (the crossing
    cell (4, 5) is wall)."""
    grid = np.zeros((size, size), bool)
    if name == "longer":
        grid[:, 4] = True
        grid[[1, 7], 4] = False
    elif name == "long_dense":
        grid[:, 5] = True
        grid[[0, 7], 5] = False
        grid[4, :] = True
        grid[4, [2, 8]] = False
    return grid


def handcrafted_level(name: str, seed: int = 0) -> Level:
    """A handcrafted level; start and object cells are drawn from ``seed`` among the free
    cells.

    The paper fixes the objects' parameters and the walls but not the positions (the
    public code draws them at random), so the seed is part of the level's identity: report
    handcrafted results over several layout seeds.
    """
    if name not in HANDCRAFTED_SPECS:
        raise ValueError(f"unknown level {name!r}; choose from {', '.join(HANDCRAFTED_SPECS)}")
    size, objects, max_steps = HANDCRAFTED_SPECS[name]
    grid = _handcrafted_walls(name, size)
    walls = np.zeros((MAX_SIZE, MAX_SIZE), bool)
    walls[:size, :size] = grid
    walls = walls.reshape(-1)
    order = np.asarray(_distinct_cells(jax.random.PRNGKey(seed), size, size))
    order = order[~walls[order]][: size * size - int(grid.sum())]  # free in-grid cells, in random order
    n = len(objects)
    pad = MAX_OBJECTS - n
    col = lambda i: np.array([o[i] for o in objects] + [0.0] * pad, np.float32)  # noqa: E731
    return Level(
        height=jnp.int32(size),
        width=jnp.int32(size),
        walls=jnp.asarray(walls),
        start=jnp.int32(order[0]),
        obj_cell=jnp.asarray(np.concatenate([order[1 : n + 1], np.zeros(pad, np.int64)]), jnp.int32),
        obj_valid=jnp.arange(MAX_OBJECTS) < n,
        obj_reward=jnp.asarray(col(0)),
        obj_p_terminate=jnp.asarray(col(1)),
        obj_p_respawn=jnp.asarray(col(2)),
        max_steps=jnp.int32(max_steps),
        lifetime=jnp.int32(HANDCRAFTED_LIFETIME),
    )


def parse_level(spec: str, seed: int = 0, dist: LevelDistribution = LevelDistribution()) -> Level:
    """A level from its command-line name: a handcrafted name, or ``random:SEED``/``random``."""
    if spec == "random":
        return sample_level(jax.random.PRNGKey(seed), dist)
    if spec.startswith("random:"):
        try:
            s = int(spec.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"bad level {spec!r}: expected random:SEED with an integer SEED") from None
        return sample_level(jax.random.PRNGKey(s), dist)
    return handcrafted_level(spec, seed)


def stack_levels(levels: list[Level]) -> Level:
    """A batch of levels with a leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *levels)


def gridworld_for(dist: LevelDistribution, observation: str = "tabular") -> GridWorld:
    """The Grid-World env whose tabular observations cover exactly ``dist``'s level space."""
    return GridWorld(observation, table_size=dist.max_size, table_objects=dist.max_objects)
