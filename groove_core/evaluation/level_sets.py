"""The Grid-World level sets of the meta-test, by name.

    heldout_NNN      held-out levels: the random distribution under `HELDOUT_SEED`
    validation_NNN   validation levels: the same distribution under `VALIDATION_SEED`
                     (they choose checkpoints; nothing is reported on them)
    NAME@LAYOUT      a handcrafted level at a layout seed (a plain NAME is layout 0)
    maze_NNN         a perfect 13×13 maze (`groove_core.envs.mazes`)

Level i of a set is a fixed function of its name and the distribution (default
`HELDOUT_DIST`, the public code's; a training run's validation uses its own), never of
how many levels are asked for.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.envs.gridworld import GridWorld
from groove_core.envs.levels import HANDCRAFTED_SPECS, LevelDistribution, gridworld_for, handcrafted_level
from groove_core.evaluation import heldout

# The held-out Grid-World set: a fixed function of these, independent of any checkpoint
# (so every method is scored on the same levels). The distribution is the public code's
# random one; an η does not depend on a table's size, so levels larger than a training
# run's are fair game.
HELDOUT_DIST = LevelDistribution()
# Validation levels (``validation_NNN``): drawn under a seed of their own, so they share
# no level with the held-out test set; used to choose checkpoints, never to report.
VALIDATION_SEED = 0x7A11D
HELDOUT_SEED = 0
NUM_HELDOUT = 64
HANDCRAFTED = tuple(HANDCRAFTED_SPECS)
HANDCRAFTED_LAYOUTS = 8  # layout seeds per handcrafted level, by default


def layout_name(level: str, layout: int) -> str:
    return f"{level}@{layout}"


def split_layout(name: str) -> tuple[str, int]:
    """``"dense@3"`` → ``("dense", 3)``; a plain handcrafted name is layout 0."""
    level, _, layout = name.partition("@")
    return level, int(layout) if layout else 0


def handcrafted_layouts(layouts: int = HANDCRAFTED_LAYOUTS) -> tuple[str, ...]:
    return tuple(layout_name(n, i) for n in HANDCRAFTED for i in range(layouts))


def heldout_name(i: int) -> str:
    return f"heldout_{i:03d}"


def validation_name(i: int) -> str:
    return f"validation_{i:03d}"


def maze_name(i: int) -> str:
    return f"maze_{i:03d}"


LEVEL_SETS = {"heldout": HELDOUT_SEED, "validation": VALIDATION_SEED}


@functools.lru_cache(maxsize=8)
def _level_set(which: str, num: int, dist: LevelDistribution):
    return jax.device_get(heldout.heldout_levels(num, LEVEL_SETS[which], dist))


def set_index(name: str) -> tuple[str, int] | None:
    which, _, index = name.rpartition("_")
    return (which, int(index)) if which in LEVEL_SETS and index.isdigit() else None


def is_layout_name(name: str) -> bool:
    level, sep, layout = name.partition("@")
    return bool(sep) and level in HANDCRAFTED and layout.isdigit() and int(layout) < 2**31


def gridworld_level(name: str, dist: LevelDistribution | None = None):
    """The `Level` of a Grid-World suite name: ``heldout_NNN`` / ``validation_NNN`` from
    ``dist`` (default `HELDOUT_DIST`, the public code's) under the set's own seed;
    ``NAME@LAYOUT`` a handcrafted level at a layout seed (a plain name is layout 0)."""
    if name.startswith("maze_") and name[5:].isdigit():
        from groove_core.envs.mazes import maze_level

        return maze_level(int(name[5:]))
    found = set_index(name)
    if found is not None:
        which, i = found
        # Level i does not depend on the set's size.
        levels = _level_set(which, max(NUM_HELDOUT, 1 << i.bit_length()), dist or HELDOUT_DIST)
        return jax.tree.map(lambda a: jnp.asarray(a[i]), levels)
    return handcrafted_level(*split_layout(name))


def layout_spread(scores: dict) -> dict:
    """Per handcrafted level, the spread of its mean score over layouts: ``{level:
    {"layouts", "mean", "std", "min", "max"}}`` from ``{env name: scores [seeds]}``."""
    by_level: dict[str, list[float]] = {}
    for name, s in scores.items():
        level, _ = split_layout(name)
        if level in HANDCRAFTED:
            by_level.setdefault(level, []).append(float(np.nanmean(s)) if np.isfinite(s).any() else float("nan"))
    out = {}
    for level, means in by_level.items():
        m = np.asarray(means, np.float64)
        ok = m[np.isfinite(m)]
        out[level] = {"layouts": len(means), "mean": float(ok.mean()) if ok.size else float("nan"),
                      "std": float(ok.std(ddof=1)) if ok.size > 1 else float("nan"),
                      "min": float(ok.min()) if ok.size else float("nan"),
                      "max": float(ok.max()) if ok.size else float("nan")}
    return out


def gridworld_env(name: str, dist: LevelDistribution | None = None) -> GridWorld:
    """Held-out and validation levels fit their distribution's table; the handcrafted five
    need the full one. A zero-initialised table's unused rows never change, so the size
    does not change a result."""
    return gridworld_for(dist or HELDOUT_DIST) if set_index(name) else GridWorld()
