"""The end-of-run checks of the chaos test (tests/integration/test_chaos.py), on a run's
final checkpoint and its scorers' journal (`services.training.scorers.JOURNAL_ENV`).

Why a journal: the antagonist cache holds, per level id, only the running mean and the
count of the returns folded in. The key of each run is not in the state: it is the
antagonist key of the step (or fault) that handed the level out, split over the padded
batch of that refresh, at the run's place in it, and that place depends on what else was
handed out then. So the scorers write down every job they ran (key, levels, seeds,
returns), and the check recomputes those jobs in this process with the same keys. The one
job no scorer runs is the first levels' (`MetaTrainer.init`, in the driver): its key comes
from the run's seed, so `init_job` rebuilds it.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import jax
import numpy as np


def read_jobs(directory: Path, treedef) -> list[dict]:
    """Every job in the journal: ``key``, ``levels`` (a pytree of ``treedef``), ``seeds``,
    ``returns``."""
    jobs = []
    for path in sorted(Path(directory).glob("*.npz")):
        with np.load(path) as z:
            leaves = [z[f"level_{i}"] for i in range(treedef.num_leaves)]
            jobs.append({"name": path.stem, "key": z["key"], "seeds": z["seeds"], "returns": z["returns"],
                         "levels": jax.tree.unflatten(treedef, leaves)})
    return jobs


def init_job(trainer) -> dict:
    """The antagonists `MetaTrainer.init` trains for the first levels, as a journal job
    (``returns`` None: nobody wrote them down; the check recomputes them)."""
    life = trainer.initial_state().lifetimes
    seeds = np.full(life.size, trainer.curriculum.seeds) if trainer.curriculum.needs_antagonist else np.zeros(life.size)
    return {"name": "init", "key": np.asarray(trainer._init_keys()[3]), "seeds": seeds.astype(np.int64),
            "returns": None, "levels": jax.device_get(life.levels)}


def level_rows(levels) -> list[bytes]:
    """One bytes string per level of ``levels`` ([n, ...] leaves): equal iff every leaf is."""
    leaves = [np.asarray(leaf) for leaf in jax.tree.leaves(levels)]
    return [b"".join(np.ascontiguousarray(leaf[i]).tobytes() for leaf in leaves) for i in range(leaves[0].shape[0])]


def stored_levels(buffer) -> tuple[np.ndarray, list[bytes]]:
    """``(ids, contents)`` of the filled slots of a `BufferState`."""
    filled = np.asarray(buffer.filled)
    rows = level_rows(buffer.levels)
    return np.asarray(buffer.ids)[filled], [r for r, f in zip(rows, filled) if f]


def runs_of(jobs: list[dict], contents: bytes) -> list[tuple[int, int]]:
    """``(job index, run index in that job's returns)`` of every run on ``contents``."""
    out = []
    for j, job in enumerate(jobs):
        start = np.concatenate([[0], np.cumsum(job["seeds"])])
        for i, row in enumerate(level_rows(job["levels"])):
            if row == contents:
                out += [(j, int(r)) for r in range(start[i], start[i + 1])]
    return out


def check_antagonists(curriculum, cache, levels: dict[int, bytes], jobs: list[dict]) -> dict:
    """For each ``level id -> contents``: the cache's mean equals the mean of ``count``
    returns recomputed here with the journal's keys (`Curriculum.antagonist_returns`, the
    scorers' own function), and each recomputed job equals what its scorer returned.

    A level's journal may hold more runs than its cache counts: runs folded into a buffer
    actor that was killed afterwards (the restored one goes back to the last snapshot), and
    runs of steps a killed driver took before its last checkpoint was replayed. Then some
    ``count`` of them must give the cached mean. Returns the figures of the check; raises
    AssertionError on any disagreement."""
    ids = np.asarray(sorted(levels), np.int32)
    mean, count = curriculum.cache_lookup(cache, ids)
    runs = {int(i): runs_of(jobs, levels[int(i)]) for i in ids}
    recomputed = {}
    for j in sorted({j for rs in runs.values() for j, _ in rs}):
        job = jobs[j]
        got = np.asarray(curriculum.antagonist_returns(job["key"], job["levels"], job["seeds"]))
        if job["returns"] is not None:
            np.testing.assert_allclose(got, job["returns"], rtol=1e-6, atol=1e-6, err_msg=f"job {job['name']}")
        recomputed[j] = got
    whole = subset = 0
    for i, m, c in zip(ids.tolist(), mean, count):
        rets = np.asarray([recomputed[j][r] for j, r in runs[i]], np.float64)
        assert c >= 1, f"level {i}: no antagonist return cached"
        assert c <= rets.size, f"level {i}: cache counts {c} runs, the scorers ran {rets.size}"
        if np.isclose(rets.mean() if c == rets.size else np.nan, m, rtol=1e-5, atol=1e-5):
            whole += 1
            continue
        assert c < rets.size, f"level {i}: cached mean {m} != {rets.mean()}, the mean of its {c} runs"
        means = (rets[list(s)].mean() for s in itertools.combinations(range(rets.size), int(c)))
        assert any(np.isclose(x, m, rtol=1e-5, atol=1e-5) for x in means), (
            f"level {i}: cached mean {m} is no mean of {c} of its {rets.size} recomputed runs {rets}")
        subset += 1
    return {"levels": int(ids.size), "all_runs": whole, "some_runs": subset,
            "jobs_recomputed": len(recomputed), "runs_recomputed": int(sum(map(len, recomputed.values())))}
