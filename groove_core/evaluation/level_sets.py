"""The Grid-World level sets of the meta-test, by name.

    heldout_NNN      held-out levels: the random distribution under `HELDOUT_SEED`
    validation_NNN   validation levels: the same distribution under `VALIDATION_SEED`
                     (they choose checkpoints; nothing is reported on them)
    NAME@LAYOUT      a handcrafted level at a layout seed (a plain NAME is layout 0)
    maze_NNN         a perfect 13×13 maze (`groove_core.envs.mazes`), generator 0
    maze_gG_NNN      maze NNN of generator G (a set of its own: `maze_g1_000` … is not `maze_000`)
    maze7_gG_NNN     a perfect 7×7 maze of generator G
    openmaze_gG_NNN  maze_gG_NNN's start and objects on an open 13×13 grid (no maze walls)
    maze150_gG_NNN   maze_gG_NNN at the training lifetime (150 updates instead of 1000)
    KIND[_gG]:N      a maze set in a list of names: its first N levels (``maze_g1:64``)

Level i of a set is a fixed function of its name and the distribution (default
`HELDOUT_DIST`, the public code's; a training run's validation uses its own), never of
how many levels are asked for.
"""

from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np

from groove_core.envs import mazes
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


MAZE_KINDS = ("maze", "maze7", "openmaze", "maze150")
_MAZE = re.compile(r"(maze|maze7|openmaze|maze150)(?:_g(\d{1,9}))?_(\d{1,9})")


def maze_name(i: int, generator: int = 0, kind: str = "maze") -> str:
    if kind not in MAZE_KINDS:
        raise ValueError(f"unknown maze kind {kind!r}; choose from {', '.join(MAZE_KINDS)}")
    return f"{kind}_{i:03d}" if generator == 0 else f"{kind}_g{generator}_{i:03d}"


def maze_parts(name: str) -> tuple[str, int, int] | None:
    """``"openmaze_g1_007"`` → ``("openmaze", 1, 7)``; None for a name that is no maze."""
    m = _MAZE.fullmatch(name)
    return (m.group(1), int(m.group(2) or 0), int(m.group(3))) if m else None


def maze_group(name: str) -> tuple[str, ...] | None:
    """A whole maze set by its prefix and count: ``"maze_g1:64"`` → maze_g1_000 … maze_g1_063."""
    prefix, sep, count = name.partition(":")
    parts = maze_parts(prefix + "_0") if sep and count.isdigit() else None
    if parts is None or int(count) < 1:
        return None
    return tuple(maze_name(i, parts[1], parts[0]) for i in range(int(count)))


def maze_of(name: str):
    """The `Level` of a maze name (`maze_parts`)."""
    kind, generator, i = maze_parts(name)
    if kind == "maze7":
        return mazes.maze_level(i, size=7, generator=generator)
    level = mazes.maze_level(i, generator=generator)
    if kind == "openmaze":
        return mazes.open_level(level)
    if kind == "maze150":
        return mazes.with_lifetime(level, mazes.TRAINING_LIFETIME)
    return level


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
    if maze_parts(name):
        return maze_of(name)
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
