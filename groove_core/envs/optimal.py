"""Exact optimum of a Grid-World level by finite-horizon dynamic programming.

The state of an episode is (cell, objects-present mask, steps taken). The optimal
policy may depend on the time left, so the value is computed by backward induction
over the level's ``max_steps`` from a zero terminal value. The Bellman backup follows
`gridworld.step` exactly: move → collect by occupancy (reward, termination with
``p_terminate``, object removed) → independent respawn of every absent valid object
(one just collected included) → truncation at ``max_steps``.

The expectation over the 2**k respawn outcomes factorises: respawns are independent,
so it is a product of one cheap operator per object acting along the mask axis
(``_expect_respawn``). A backup costs O(cells · masks · (objects + NUM_ACTIONS)): by
default every cell of the padded grid and every mask of MAX_OBJECTS objects; a level space
of smaller grids with fewer objects (``table_size``, ``table_objects``, as `GridWorld`
has them) needs only the first ``table_size`` rows of cells and 2**table_objects masks,
and gives the same values there, to the last bit, several times faster.

Values are undiscounted episodic returns, the quantity every regret in the project
compares (see ARCHITECTURE.md, "Definitions everyone shares").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from groove_core.envs.gridworld import (
    MAX_CELLS,
    MAX_OBJECTS,
    MAX_SIZE,
    NUM_ACTIONS,
    NUM_MASKS,
    EnvState,
    Level,
    mask_index,
    move,
)

_MASKS = jnp.arange(NUM_MASKS, dtype=jnp.int32)  # [NUM_MASKS]
_BITS = jnp.left_shift(1, jnp.arange(MAX_OBJECTS, dtype=jnp.int32))  # [MAX_OBJECTS]


def _move_table(level: Level, num_cells: int = MAX_CELLS) -> jax.Array:
    """Next cell of every (cell, action): int32 [num_cells, NUM_ACTIONS]."""
    cells = jnp.arange(num_cells, dtype=jnp.int32)
    actions = jnp.arange(NUM_ACTIONS, dtype=jnp.int32)
    return jax.vmap(lambda c: jax.vmap(lambda a: move(c, a, level))(actions))(cells)


def _collection_tables(level: Level, num_cells: int = MAX_CELLS, num_objects: int = MAX_OBJECTS):
    """What landing on a cell with a given mask does, before respawn.

    Returns ``reward`` and ``p_continue`` (float32 [num_cells, 2**num_objects]) and
    ``after`` (int32, the same shape), the mask once the objects there are removed.
    Sums over objects mirror `step`, which would also sum if two objects shared a cell.
    """
    cells = jnp.arange(num_cells, dtype=jnp.int32)
    masks, bits = _MASKS[: 1 << num_objects], _BITS[:num_objects]
    # [cells, objects]: which valid objects sit on each cell
    on_cell = (level.obj_cell[None, :num_objects] == cells[:, None]) & level.obj_valid[None, :num_objects]
    # [masks, objects]: which objects each mask has present
    present = (masks[:, None] & bits[None, :]) != 0
    here = on_cell[:, None, :] & present[None, :, :]  # [cells, masks, objects]
    reward = jnp.sum(jnp.where(here, level.obj_reward[:num_objects], 0.0), axis=-1)
    p_term = jnp.sum(jnp.where(here, level.obj_p_terminate[:num_objects], 0.0), axis=-1)
    # `step` terminates when uniform < p_term, so a summed p_term above 1 is certain.
    p_continue = 1.0 - jnp.clip(p_term, 0.0, 1.0)
    cell_bits = jnp.sum(jnp.where(on_cell, bits, 0), axis=-1)  # [cells]
    after = masks[None, :] & ~cell_bits[:, None]
    return reward.astype(jnp.float32), p_continue.astype(jnp.float32), after


def _expect_respawn(values: jax.Array, p_respawn: jax.Array) -> jax.Array:
    """E over independent respawns of ``values[c, respawned(m)]``.

    values: float32 [cells, 2**objects], indexed by the mask *after* respawn;
    p_respawn: float32 [≥ objects], zero for padding objects. Returns the same
    shape, indexed by the mask *before* respawn. For object k, a mask without bit k
    becomes m | bit k with probability p_k; masks with bit k are unchanged. The
    per-object operators commute, so one pass per object gives the full expectation.
    (A padding object's pass is the identity, so leaving it out changes no bit.)
    """
    x = values
    num_cells, num_masks = values.shape
    for k in range(num_masks.bit_length() - 1):  # static: the mask axis splits as [high, bit k, low]
        p = p_respawn[k]
        y = x.reshape(num_cells, num_masks >> (k + 1), 2, 1 << k)
        absent = (1.0 - p) * y[:, :, 0, :] + p * y[:, :, 1, :]
        x = jnp.stack([absent, y[:, :, 1, :]], axis=2).reshape(num_cells, num_masks)
    return x


def _backup_fn(level: Level, num_cells: int = MAX_CELLS, num_objects: int = MAX_OBJECTS):
    """The Bellman backup V_{n-1 steps left} → Q_{n steps left} of ``level``, over the
    first ``num_cells`` cells and the masks of the first ``num_objects`` objects."""
    next_cell = _move_table(level, num_cells)  # [cells, NUM_ACTIONS]
    reward, p_continue, after = _collection_tables(level, num_cells, num_objects)
    p_respawn = jnp.where(level.obj_valid, level.obj_p_respawn, 0.0).astype(jnp.float32)

    def backup(v_next: jax.Array) -> jax.Array:
        """v_next: float32 [cells, masks] → Q float32 [NUM_ACTIONS, cells, masks].

        Actions lead so that each action's Q is a plain row gather; one 3-D gather with
        the actions inside ran several times slower on CPU.
        """
        w = _expect_respawn(v_next, p_respawn)  # indexed by the mask before respawn
        # Value of landing on cell c' with mask m: [cells, masks]
        land = reward + p_continue * jnp.take_along_axis(w, after, axis=1)
        return jnp.stack([land[next_cell[:, a]] for a in range(NUM_ACTIONS)])

    return backup


def optimal_value_table(level: Level, table_size: int = MAX_SIZE, table_objects: int = MAX_OBJECTS) -> jax.Array:
    """V at the start of an episode, for every (cell, mask): float32
    [table_size · MAX_SIZE, 2**table_objects] (by default [MAX_CELLS, NUM_MASKS]).

    The level must fit the table (height ≤ table_size, its objects among the first
    table_objects); rows of cells outside the grid or on walls, and masks with padding
    bits, are meaningless but finite. ``max_steps`` is dynamic, so a batch of levels vmaps.
    """
    # Cells are row-major over the padded grid and moves never leave the level's rows,
    # so the first table_size rows are closed under the dynamics.
    num_cells = table_size * MAX_SIZE
    backup = _backup_fn(level, num_cells, table_objects)
    v0 = jnp.zeros((num_cells, 1 << table_objects), jnp.float32)
    return jax.lax.fori_loop(0, level.max_steps, lambda _, v: jnp.max(backup(v), axis=0), v0)


def optimal_return(level: Level, table_size: int = MAX_SIZE, table_objects: int = MAX_OBJECTS) -> jax.Array:
    """Expected undiscounted episodic return of the optimal policy from the start state.

    float32 []; jit-able and vmappable over a batch of levels. ``table_size`` and
    ``table_objects`` (static) bound the level space as in `optimal_value_table`.
    """
    v = optimal_value_table(level, table_size, table_objects)
    return v[level.start, mask_index(level.obj_valid)]


def optimal_returns(levels: Level) -> jax.Array:
    """`optimal_return` of each level of a batch (leading axis): float32 [B].

    Levels run one after another (``lax.map``), each for its own horizon. A ``vmap``
    gives the same numbers but steps every level to the batch's longest ``max_steps``
    (masking the rest), which on CPU made a batch of random levels several times
    slower; prefer vmap only where one level leaves an accelerator idle.
    """
    return jax.lax.map(optimal_return, levels)


def optimal_q_values(level: Level, horizon: int, table_size: int = MAX_SIZE,
                     table_objects: int = MAX_OBJECTS) -> jax.Array:
    """Q for every number of steps left up to a static ``horizon``.

    float32 [horizon, table_size · MAX_SIZE, 2**table_objects, NUM_ACTIONS] (by default
    [horizon, MAX_CELLS, NUM_MASKS, NUM_ACTIONS]); entry n - 1 is Q with n steps left.
    Only the level's dynamics enter (not its ``max_steps``), because the backup is the
    same at every step. ``table_size`` and ``table_objects`` (static) bound the level
    space as in `optimal_value_table`: a level's cells and masks index the smaller table
    just as they index the full one, so a long horizon fits in memory. Meant for tests
    and greedy rollouts.
    """
    num_cells = table_size * MAX_SIZE
    backup = _backup_fn(level, num_cells, table_objects)

    def one_more_step(v, _):
        q = backup(v)  # [NUM_ACTIONS, cells, masks]
        return jnp.max(q, axis=0), jnp.transpose(q, (1, 2, 0))

    v0 = jnp.zeros((num_cells, 1 << table_objects), jnp.float32)
    _, qs = jax.lax.scan(one_more_step, v0, None, length=horizon)
    return qs


def greedy_action(q_values: jax.Array, state: EnvState, level: Level) -> jax.Array:
    """The optimal (time-dependent) action in ``state``: int32 [].

    q_values: from `optimal_q_values` with horizon >= level.max_steps (and a table the
    level fits).
    """
    steps_left = level.max_steps - state.t
    q = q_values[steps_left - 1, state.cell, mask_index(state.present)]  # [NUM_ACTIONS]
    return jnp.argmax(q).astype(jnp.int32)
