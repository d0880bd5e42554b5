"""The scorer pool's cache bookkeeping (`ScoreBook`), in process: whatever order the
antagonist scores come back in, and whenever they are looked up, the cache equals the
core's synchronous `Curriculum.score_handed_out` sequence, leaf for leaf — replayed
levels' extra seeds included."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from groove_core import records
from groove_core.records import AntagonistRefresh
from groove_core.metatrain import trainer_for
from services.config import job as config
from services.training.scorers import LocalPool, ScoreBook, Scorer

from tree_checks import assert_trees_equal

N = 4  # levels handed out per refresh


@pytest.fixture(scope="module")
def trainer():
    return trainer_for(config.resolve("smoke").global_core())


class HeldPool:
    """Scores in this process but reports nothing ready until `release`d."""

    def __init__(self, cfg):
        self.scorer = Scorer(cfg)
        self.submitted = 0
        self.released: set[int] = set()
        self.forced: list[int] = []

    def submit(self, job):
        self.submitted += 1
        return self.submitted - 1

    def ready(self, handle) -> bool:
        return handle in self.released

    def result(self, handle, job):
        if handle not in self.released:
            self.forced.append(handle)
        return self.scorer.score(*job)


def refreshes(trainer, count=8, seed=0):
    """Hand-outs like the loop's: N levels a time, most fresh with new ids, some replays
    of earlier ones (which add a seed); the ids of the last 5 hand-outs are kept (older
    ones pruned). Each an `AntagonistRefresh`."""
    rng = np.random.default_rng(seed)
    out, handed = [], []
    for i in range(count):
        keys = jax.random.split(jax.random.PRNGKey(100 + i), N + 1)
        levels = jax.device_get(jax.vmap(trainer.generate)(keys[1:]))
        ids = np.arange(i * N, (i + 1) * N, dtype=np.int32)
        replayed = (rng.random(N) < 0.3) & (i > 0)
        replayed[0] = False
        for j in np.nonzero(replayed)[0]:  # a replay of a level handed out before
            ids[j] = rng.choice(np.concatenate(handed[-4:]))
        handed.append(ids)
        keep = np.unique(np.concatenate(handed[-5:]))
        restarts = records.Restarts(rows=np.arange(N, dtype=np.int32), valid=np.ones(N, bool), levels=levels,
                               level_ids=ids, key=np.asarray(keys[0]))
        out.append(AntagonistRefresh(np.asarray(keys[0]), keep, restarts, replayed))
    return out


def core_caches(trainer, args):
    cache, caches = trainer.init().cache, []
    for refresh in args:
        cache = trainer.curriculum.score_handed_out(cache, refresh)
        caches.append(cache)
    return caches


def test_out_of_order_scores_give_the_core_cache(trainer):
    args = refreshes(trainer)
    want = core_caches(trainer, args)
    pool = HeldPool(trainer.cfg)
    book = ScoreBook(trainer.curriculum, pool, trainer.init().cache)
    assert any(a.replayed.any() for a in args)  # some replays add a seed
    for i, a in enumerate(args):
        book.refresh(a)
        if i == 3:
            # A lifetime on a level of refresh 2 ends: only refreshes 0..2 are waited for.
            # (Ids that refresh 3 does not replay; a replayed id waits for its new seed too.)
            ids = args[2].restarts.level_ids[~args[2].replayed]
            ids = ids[~np.isin(ids, args[3].restarts.level_ids)]
            assert ids.size
            got = book.lookup(ids)
            ref = [np.asarray(x) for x in trainer_lookup(want[3], ids)]
            assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])
            assert (got[1] > 0).all()
            assert pool.forced == [0, 1, 2] and book.waits == 1 and book.in_flight == 1
        if i == 5:
            pool.released |= {5, 4}  # come back out of order; nothing before them is missing
    pool.released |= set(range(pool.submitted))
    # Ids nobody looked up come in without a wait.
    before = book.waits
    assert_trees_equal(book.cache(), want[-1])
    assert book.waits == before and book.in_flight == 0


def trainer_lookup(cache, ids):
    from groove_core.curriculum import antagonist_cache

    return antagonist_cache.lookup(cache, ids)


def test_local_pool_is_the_synchronous_core(trainer):
    args = refreshes(trainer, count=3, seed=1)
    book = ScoreBook(trainer.curriculum, LocalPool(trainer.cfg), trainer.init().cache)
    for a, want in zip(args, core_caches(trainer, args)):
        book.refresh(a)
        assert book.in_flight == 0
        assert_trees_equal(book.cache(), want)
    assert book.waits == 0


def test_journal_keeps_each_job_once_and_recomputes(trainer, tmp_path, monkeypatch):
    """With `JOURNAL_ENV` set, a scorer writes each job it ran (key, levels, seeds,
    returns); the same job run again (its first scorer died) lands on the same file, and
    the core recomputes its returns from what was written."""
    from services.training.scorers import JOURNAL_ENV

    monkeypatch.setenv(JOURNAL_ENV, str(tmp_path))
    scorer = Scorer(trainer.cfg)
    key, _, restarts, _ = refreshes(trainer, count=1, seed=2)[0]
    seeds = np.array([2, 0, 1, 2])
    returns = scorer.score(key, restarts.levels, seeds)
    Scorer(trainer.cfg).score(key, restarts.levels, seeds)  # a rerun of the same job
    (path,) = tmp_path.glob("*.npz")
    with np.load(path) as z:
        assert np.array_equal(z["key"], key) and np.array_equal(z["seeds"], seeds)
        assert np.array_equal(z["returns"], returns) and returns.shape == (5,)
        leaves = [z[f"level_{i}"] for i in range(len(jax.tree.leaves(restarts.levels)))]
    levels = jax.tree.unflatten(jax.tree.structure(restarts.levels), leaves)
    assert_trees_equal(levels, restarts.levels)
    assert np.array_equal(trainer.curriculum.antagonist_returns(key, levels, seeds), returns)
    scorer.score(key, restarts.levels, np.array([1, 1, 1, 1]))  # another job: another file
    assert len(list(tmp_path.glob("*.npz"))) == 2 and not list(tmp_path.glob("*.tmp"))


def test_a_scorer_lost_while_the_run_starts_is_started_again_and_one_never_created_is_refused(
        ray_cluster, monkeypatch, tmp_path):
    """A scorer whose node dies before it answers (seen on the network-namespace cluster: the
    run failed on it) is replaced; one Ray cannot place is a one-line error after the bound."""
    import os

    import pytest

    from services.runtime.errors import RuntimeFailure
    from services.training import scorers

    ray = ray_cluster

    class Flaky:
        def __init__(self, marker):
            self.marker = marker

        def ready(self):
            if not os.path.exists(self.marker):  # the first to answer dies, as on a lost node
                open(self.marker, "w").close()
                os._exit(1)
            return True

    marker, made = str(tmp_path / "died-once"), []
    flaky = ray.remote(num_cpus=0, max_restarts=0)(Flaky)
    monkeypatch.setattr(scorers, "start_scorer", lambda cfg, cpus: made.append(cpus) or flaky.remote(marker))
    assert len(scorers.start_scorers(None, 2, 0.5, bound_s=60)) == 2 and len(made) == 3
    nowhere = ray.remote(num_cpus=0, resources={"no_such_node": 1})(Flaky)
    monkeypatch.setattr(scorers, "start_scorer", lambda cfg, cpus: nowhere.remote(marker))
    with pytest.raises(RuntimeFailure, match=r"scorer 0 was not created in 2 s: it asks CPU 0.5; free: "):
        scorers.start_scorers(None, 1, 0.5, bound_s=2)
