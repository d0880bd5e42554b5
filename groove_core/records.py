"""The records that cross from one phase of a meta-step to the next, in one place.

  learner phase ──Ended──► curriculum phase ──Restarts──► the learners' next call
                                    └──AntagonistRefresh──► plan ──AntagonistJob──► scorers

Each is a plain pytree (or tuple) of arrays, so it goes through the object store, a
checkpoint and `jax.jit` alike; the engines move them and never look inside.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np
from flax import struct


@struct.dataclass
class Ended:
    """The lifetimes that end this step, as a padded list of global rows.

    ``valid``: the entry is a row that starts over. ``evaluated``: it was evaluated (a
    row lost with its learner is not). ``report``: its lifetime lasted its level's whole
    lifetime, so it is an equal-budget comparison with the antagonist: scored, reported
    to the buffer, counted in the A2C-normalised return. A staggered first generation
    trains η but is not reported."""

    rows: jax.Array  # int32 [P]
    valid: jax.Array  # bool [P]
    evaluated: jax.Array  # bool [P]
    report: jax.Array  # bool [P]
    level_ids: jax.Array  # int32 [P]
    levels: Any  # [P, ...]
    final_return: jax.Array  # float32 [P]: the final policy's return
    random_return: jax.Array  # float32 [P]: the uniform-random policy's
    optimal_return: jax.Array  # float32 [P]: the DP optimum
    pvl: jax.Array  # float32 [P]: positive value loss of the last meta-step
    l1_value_loss: jax.Array  # float32 [P]

    @property
    def num(self) -> int:
        return int(np.asarray(self.valid).sum())


@struct.dataclass
class Restarts:
    """Rows that start over, as a padded list: entry j restarts global row ``rows[j]`` on
    ``levels[j]`` (id ``level_ids[j]``) when ``valid[j]``. ``key`` draws the fresh agents:
    row r's from ``fold_in(key, r)``. A record for all rows of a run; each learner applies
    the entries of its own rows and drops the rest."""

    rows: jax.Array  # int32 [P]
    valid: jax.Array  # bool [P]
    levels: Any  # [P, ...]
    level_ids: jax.Array  # int32 [P]
    key: jax.Array  # the fresh agents' key


class AntagonistRefresh(NamedTuple):
    """What a hand-out asks of the antagonists: keep only ``keep_ids`` (stored or in
    flight), and train the runs the handed-out levels of ``restarts`` are owed (a fresh
    level its seeds, a replay one more up to the cap), with ``key``."""

    key: Any
    keep_ids: np.ndarray  # int32 [k]
    restarts: Restarts
    replayed: np.ndarray  # bool [P]


class AntagonistJob(NamedTuple):
    """The runs a refresh was planned to train: ``seeds[i]`` runs on ``levels[i]``, run j
    of the job for level ``run_ids[j]``, all keyed from ``key``."""

    key: Any
    levels: Any  # [n, ...]
    seeds: np.ndarray  # int [n]
    run_ids: np.ndarray  # int32 [Σ seeds]
