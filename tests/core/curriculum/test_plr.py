"""The PLR level buffer: a reference model, probability laws, replay gating, sampling.

Small capacities and a tiny level pytree keep every jitted function to one compile per
sampler; hypothesis then feeds it many values.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from groove_core.curriculum import plr
from groove_core.envs.levels import sample_level

CAP = 8
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def tiny_level(k):
    """A toy level pytree whose contents are a function of the integer k (distinct k ⇒
    distinct level, equal k ⇒ equal level). Distinct levels often share leaves and
    leading elements, so equality must look at every element of every leaf."""
    return {"cells": jnp.array([k // 4, k % 4], jnp.int32), "reward": jnp.float32(0.5 * (k % 3))}


def tiny_generate(key):
    return tiny_level(jax.random.randint(key, (), 100, 10_000))


TEMPLATE = tiny_level(0)


class Jitted:
    """One sampler's methods, jitted once."""

    def __init__(self, sampler, n=16):
        self.s = sampler
        self.insert = jax.jit(sampler.insert)
        self.update_score = jax.jit(sampler.update_score)
        self.report = jax.jit(sampler.report)
        self.insert_batch = jax.jit(sampler.insert_batch)
        self.probs = jax.jit(sampler.sample_probabilities)
        self.n = n
        self.hand_out_rows = jax.jit(lambda k, s, rows, a: sampler.hand_out(k, s, tiny_generate, rows, a))

    def hand_out(self, key, state, active=None, rows=None):
        """Levels for rows ``rows`` (default 0..n−1) of a run of n lifetimes."""
        rows = jnp.arange(self.n, dtype=jnp.int32) if rows is None else jnp.asarray(rows, jnp.int32)
        active = jnp.ones(rows.shape[0], bool) if active is None else jnp.asarray(active)
        return self.hand_out_rows(key, state, rows, active)

    def init(self):
        return self.s.init(TEMPLATE, self.n)


@pytest.fixture(scope="module")
def main():
    return Jitted(plr.LevelSampler(capacity=CAP, replay_prob=0.5, min_fill=3, temperature=1.0, staleness_coef=0.3))


@pytest.fixture(scope="module")
def small():
    # Capacity 4 against 12 distinct levels: the buffer is full and evicting most of the time.
    return Jitted(plr.LevelSampler(capacity=4, min_fill=2, temperature=1.0, staleness_coef=0.3))


@pytest.fixture(scope="module")
def rank0():
    return Jitted(plr.LevelSampler(capacity=CAP, temperature=1.0, staleness_coef=0.0))


def contents(state):
    """Level k per slot (None where empty), read back from the stored pytree."""
    cells = np.asarray(state.levels["cells"])
    ks = cells[:, 0] * 4 + cells[:, 1]
    return [int(k) if f else None for k, f in zip(ks, np.asarray(state.filled))]


def make_state(scores, filled, last_played, episode_count, cap=CAP):
    """A buffer with given arrays (levels k = slot), for the probability laws."""
    base = plr.LevelSampler(capacity=cap).init(TEMPLATE, 16)
    return base.replace(
        scores=jnp.asarray(scores, jnp.float32),
        filled=jnp.asarray(filled, bool),
        last_played=jnp.asarray(last_played, jnp.int32),
        episode_count=jnp.int32(episode_count),
        ids=jnp.where(jnp.asarray(filled, bool), jnp.arange(cap), -1).astype(jnp.int32),
        next_id=jnp.int32(cap),
    )


# -- the reference model --------------------------------------------------------------


class Model:
    """Plain-Python statement of the buffer's semantics (see `LevelSampler.insert`)."""

    def __init__(self, cap, duplicate_check=True):
        self.slots = [None] * cap  # dict(k, score, lp, id)
        self.c = 0
        self.next_id = 0
        self.dup = duplicate_check

    def insert(self, k, score, lid):
        self.c += 1
        self.next_id = max(self.next_id, lid + 1)
        if not math.isfinite(score):
            return -1
        if self.dup:
            for j, s in enumerate(self.slots):
                if s is not None and s["k"] == k:
                    s.update(score=score, lp=self.c)
                    return j
        new = dict(k=k, score=score, lp=self.c, id=lid)
        for j, s in enumerate(self.slots):
            if s is None:
                self.slots[j] = new
                return j
        victim = min(range(len(self.slots)), key=lambda j: (self.slots[j]["score"], self.slots[j]["lp"], j))
        if score > self.slots[victim]["score"]:
            self.slots[victim] = new
            return victim
        return -1

    def update(self, j, score, lid):
        self.c += 1
        s = self.slots[j] if 0 <= j < len(self.slots) else None
        if s is None or s["id"] != lid or not math.isfinite(score):
            return False
        s.update(score=score, lp=self.c)
        return True

    def report(self, k, score, lid):
        for j, s in enumerate(self.slots):
            if s is not None and s["id"] == lid:
                return j if self.update(j, score, lid) else -1
        return self.insert(k, score, lid)


def assert_matches_model(state, model):
    filled = np.asarray(state.filled)
    assert list(filled) == [s is not None for s in model.slots]
    assert contents(state) == [None if s is None else s["k"] for s in model.slots]
    for j, s in enumerate(model.slots):
        if s is not None:
            assert float(state.scores[j]) == pytest.approx(s["score"])
            assert int(state.last_played[j]) == s["lp"]
            assert int(state.ids[j]) == s["id"]
    assert int(state.episode_count) == model.c
    assert int(state.next_id) == model.next_id
    stored = [k for k in contents(state) if k is not None]
    assert len(stored) == len(set(stored)), "a level is stored twice"


SCORES = st.sampled_from([-1.0, 0.0, 0.5, 1.0, 1.0, 2.0, 3.0, float("nan"), float("inf")])
OPS = st.lists(
    st.tuples(
        st.sampled_from(["insert", "report_new", "report_old", "update"]),
        st.integers(0, 11),  # level contents k: few distinct, so duplicates are common
        SCORES,
        st.integers(-1, 4),  # update: slot (out of range at both ends)
        st.booleans(),  # update: with the slot's true id or a wrong one
    ),
    max_size=40,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(OPS)
def test_buffer_follows_reference_model(small, ops):
    main, cap = small, 4
    state, model = main.init(), Model(cap)
    handed = {}  # id -> k, the levels "handed out" so far
    for kind, k, score, j, true_id in ops:
        if kind == "update":
            lid = int(state.ids[j]) if (true_id and 0 <= j < cap) else 10_000
            state, ok = main.update_score(state, j, score, lid)
            assert bool(ok) == model.update(j, score, lid)
        else:
            if kind == "report_old" and handed:
                lid = sorted(handed)[k % len(handed)]
                k = handed[lid]
            else:
                lid = model.next_id
                handed[lid] = k
            fn, ref = (main.insert, model.insert) if kind == "insert" else (main.report, model.report)
            state, slot = fn(state, tiny_level(k), score, lid)
            assert int(slot) == ref(k, score, lid)
        assert_matches_model(state, model)


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(-3, 3)), max_size=24, unique_by=lambda t: t[0]))
def test_holds_the_top_capacity_scores_of_distinct_offers(main, offers):
    state = main.init()
    n = 24
    ks = np.zeros(n, np.int32)
    scores = np.zeros(n, np.float32)
    for i, (k, s) in enumerate(offers):
        ks[i], scores[i] = k, s
    valid = np.arange(n) < len(offers)
    levels = jax.vmap(tiny_level)(jnp.asarray(ks))
    state, slots = main.insert_batch(state, levels, jnp.asarray(scores), jnp.arange(n), jnp.asarray(valid))
    stored = {k: float(s) for k, s, f in zip(contents(state), np.asarray(state.scores), np.asarray(state.filled)) if f}
    offered = dict(offers)
    assert len(stored) == min(len(offers), CAP)
    assert all(offered[k] == s for k, s in stored.items()), "a stored score is not the one offered"
    assert sorted(stored.values(), reverse=True) == sorted(offered.values(), reverse=True)[:CAP]
    # Every offer that did not stay was refused or later evicted, never silently dropped:
    # the slot an accepted offer got holds it unless a later offer took that slot.
    slots = np.asarray(slots)
    for i in range(len(offers)):
        if slots[i] >= 0 and not np.any(slots[i + 1 : len(offers)] == slots[i]):
            assert contents(state)[slots[i]] == offers[i][0]
    assert int(state.episode_count) == len(offers)


def test_duplicate_check_off_stores_copies():
    j = Jitted(plr.LevelSampler(capacity=4, duplicate_check=False))
    state = j.init()
    for i in range(3):
        state, _ = j.insert(state, tiny_level(5), float(i), i)
    assert contents(state) == [5, 5, 5, None]
    j = Jitted(plr.LevelSampler(capacity=4))
    state = j.init()
    for i in range(3):
        state, slot = j.insert(state, tiny_level(5), float(i), i)
        assert int(slot) == 0
    assert contents(state) == [5, None, None, None]
    assert float(state.scores[0]) == 2.0 and int(state.ids[0]) == 0  # latest score, first id


# -- the sampling distribution ----------------------------------------------------------


BUFFERS = st.integers(0, CAP).flatmap(
    lambda n: st.tuples(
        st.lists(st.sampled_from([-2.0, -0.5, 0.0, 0.3, 1.0, 1.0, 4.0]), min_size=CAP, max_size=CAP),
        st.lists(st.booleans(), min_size=CAP, max_size=CAP),
        st.lists(st.integers(0, 20), min_size=CAP, max_size=CAP),
    )
)


def random_state(draw):
    scores, filled, lp = draw
    return make_state(scores, filled, lp, 20), np.asarray(filled)


@SETTINGS
@given(BUFFERS)
def test_probabilities_sum_to_one_on_filled_and_vanish_on_empty(main, draw):
    state, filled = random_state(draw)
    p = np.asarray(main.probs(state))
    assert np.all(p >= 0) and np.all(np.isfinite(p))
    assert np.all(p[~filled] == 0)
    assert p.sum() == pytest.approx(1.0 if filled.any() else 0.0, abs=1e-5)


@SETTINGS
@given(BUFFERS)
def test_rank_prioritisation_orders_by_score(rank0, draw):
    state, filled = random_state(draw)
    p = np.asarray(rank0.probs(state))
    s = np.asarray(state.scores)
    idx = np.flatnonzero(filled)
    ranks = {a: 1 + np.sum(s[idx] > s[a]) for a in idx}  # competition ranking: ties share
    norm = sum(1 / r for r in ranks.values())
    for a in idx:
        assert p[a] == pytest.approx((1 / ranks[a]) / norm, rel=1e-5)
        for b in idx:
            if s[a] > s[b]:
                assert p[a] > p[b]
            elif s[a] == s[b]:
                assert p[a] == pytest.approx(p[b], rel=1e-6)


def test_temperature_limits():
    scores = [3.0, 1.0, 3.0, 0.5, 2.0, -1.0, 0.0, 0.0]
    filled = [True] * 6 + [False] * 2
    state = make_state(scores, filled, [0] * CAP, 0)
    hot = np.asarray(plr.LevelSampler(capacity=CAP, temperature=1e3, staleness_coef=0.0).sample_probabilities(state))
    np.testing.assert_allclose(hot[:6], 1 / 6, rtol=1e-2)
    cold = np.asarray(plr.LevelSampler(capacity=CAP, temperature=1e-3, staleness_coef=0.0).sample_probabilities(state))
    np.testing.assert_allclose(cold, [0.5, 0, 0.5, 0, 0, 0, 0, 0], atol=1e-6)  # the tied top share it
    prop = plr.LevelSampler(capacity=CAP, prioritisation="proportional", temperature=0.5, staleness_coef=0.0)
    p = np.asarray(prop.sample_probabilities(state))
    w = np.maximum(np.asarray(scores[:6]), 0) ** 2
    np.testing.assert_allclose(p[:6], w / w.sum(), rtol=1e-5)
    negative = make_state([-1.0, -2.0, 0.0, 0, 0, 0, 0, 0], [True] * 3 + [False] * 5, [0] * CAP, 0)
    np.testing.assert_allclose(np.asarray(prop.sample_probabilities(negative))[:3], 1 / 3, rtol=1e-6)


def test_staleness_term_and_its_growth(main):
    rho1 = plr.LevelSampler(capacity=CAP, staleness_coef=1.0)
    state = make_state([1.0] * CAP, [True] * 4 + [False] * 4, [2, 5, 9, 10, 0, 0, 0, 0], 10)
    np.testing.assert_allclose(rho1.sample_probabilities(state), [8 / 14, 5 / 14, 1 / 14, 0, 0, 0, 0, 0], rtol=1e-6)
    # Replaying slot 0 again and again: the others grow staler by one per episode, and
    # the staleness term puts all its mass on them, in proportion to staleness.
    state = main.init()
    for k in range(4):
        state, _ = main.insert(state, tiny_level(k), float(k), k)
    np.testing.assert_array_equal(plr.staleness(state)[:4], [3, 2, 1, 0])
    before = np.asarray(plr.staleness(state))
    for _ in range(3):
        state, ok = main.update_score(state, 0, 2.5, 0)
        assert bool(ok)
        s = np.asarray(plr.staleness(state))
        np.testing.assert_array_equal(s[1:4], before[1:4] + 1)
        assert s[0] == 0
        np.testing.assert_allclose(main.s.staleness_probabilities(state)[:4], s[:4] / s.sum(), rtol=1e-6)
        before = s


# -- replay gating and sampling -----------------------------------------------------


@SETTINGS
@given(st.integers(0, CAP), st.integers(0, 2**31 - 1))
def test_replay_never_before_min_fill(main, n, seed):
    state = make_state([1.0] * CAP, np.arange(CAP) < n, [0] * CAP, 0)
    key = jax.random.PRNGKey(seed)
    state2, levels, replayed, ids, _ = main.hand_out(key, state)
    replayed, ids = np.asarray(replayed), np.asarray(ids)
    if n < main.s.min_fill_count:
        assert not replayed.any()
    else:
        # 16 rows want a replay w.p. 0.5 each, and min(n, wanted) of them get one.
        assert replayed.any() and not replayed.all()
        assert replayed.sum() <= n
    assert np.all((ids[replayed] >= 0) & (ids[replayed] < n)) and np.all(ids[~replayed] >= CAP)


def test_replay_prob_extremes_and_min_fill_forms():
    full = make_state([1.0] * CAP, [True] * CAP, [0] * CAP, 0)
    for prob, expect in ((1.0, CAP), (0.0, 0)):
        j = Jitted(plr.LevelSampler(capacity=CAP, replay_prob=prob))
        replayed = np.asarray(j.hand_out(jax.random.PRNGKey(0), full)[2])
        assert replayed.sum() == expect  # 16 rows, 8 eligible levels: 8 replay, 8 fresh
    assert plr.LevelSampler(capacity=10, min_fill=0.25).min_fill_count == 3
    assert plr.LevelSampler(capacity=10, min_fill=4).min_fill_count == 4
    assert plr.LevelSampler(capacity=10, min_fill=0.0).min_fill_count == 1
    assert plr.LevelSampler(capacity=10, min_fill=1.0).min_fill_count == 10


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(capacity=0),
        dict(replay_prob=1.5),
        dict(min_fill=1.5),
        dict(capacity=4, min_fill=5),
        dict(min_fill=True),
        dict(prioritisation="topk"),
        dict(temperature=0.0),
        dict(staleness_coef=-0.1),
    ],
)
def test_impossible_hyperparameters_are_refused(kwargs):
    with pytest.raises(ValueError):
        plr.LevelSampler(**kwargs)


@pytest.mark.parametrize(
    "filled",
    [[True] * 6 + [False] * 2, [False, True, True, False, True, True, True, True]],
    ids=["empty-tail", "holes"],
)
def test_sampled_frequencies_match_sample_probabilities(main, filled):
    scores = [2.0, 0.5, 3.0, 1.0, 1.0, -1.0, 0.0, 0.0]
    state = make_state(scores, filled, [1, 7, 3, 0, 9, 4, 2, 8], 10)
    full = np.asarray(filled)
    p = np.asarray(main.probs(state), np.float64)[full]
    n = 20_000
    draws = np.asarray(main.s.sample_replay(jax.random.PRNGKey(7), state, (n,)))
    counts = np.bincount(draws, minlength=CAP)
    assert counts[~full].sum() == 0, "an empty slot was sampled"
    chi2 = lambda q: stats.chisquare(counts[full], n * q / q.sum()).pvalue  # noqa: E731
    assert chi2(p) > 1e-3
    # The same test rejects a wrong law, e.g. deterministic top-2 or plain uniform.
    top2 = np.where(np.asarray(scores)[full] >= np.sort(np.asarray(scores)[full])[-2], 1.0, 0.01)
    assert chi2(top2) < 1e-12
    assert chi2(np.ones(full.sum())) < 1e-12


def test_hand_out_gives_fresh_ids_and_stores_nothing_unscored(main):
    state = main.init()
    key = jax.random.PRNGKey(3)
    active = jnp.arange(16) < 10
    state, levels, replayed, ids, _ = main.hand_out(key, state, active)
    assert not np.asarray(replayed).any() and int(plr.num_filled(state)) == 0  # unscored: not stored
    np.testing.assert_array_equal(ids, list(range(10)) + [-1] * 6)
    assert int(state.next_id) == 10
    np.testing.assert_array_equal(state.live_ids, list(range(10)) + [-1] * 6)
    # Their scores arrive: now they are stored and replay can start.
    state, stored = jax.jit(main.s.report_batch)(state, levels, jnp.arange(16.0), ids, active)
    np.testing.assert_array_equal(np.asarray(stored), list(range(CAP)) + [0, 1] + [-1] * 6)
    assert sorted(np.asarray(state.scores)) == list(range(2, 10))  # 8 and 9 evicted 0 and 1
    fracs = []
    for i in range(40):
        # The 16 rows start over: their old levels leave the in-flight set, so every
        # stored level is eligible again.
        state, levels, replayed, ids, info = main.hand_out(jax.random.PRNGKey(i), state)
        replayed, ids = map(np.asarray, (replayed, ids))
        fracs.append(replayed.mean())
        slots = [int(np.flatnonzero(np.asarray(state.ids) == i)[0]) for i in ids[replayed]]
        assert np.all(plr.staleness(state)[np.asarray(slots, int)] == 0)
        # A replayed level is exactly the stored one; replays of one call are distinct.
        np.testing.assert_array_equal(np.asarray(levels["cells"])[replayed], np.asarray(state.levels["cells"])[slots])
        assert len(set(ids[replayed])) == replayed.sum()
        fresh = ids[~replayed]
        assert len(set(fresh)) == len(fresh) and np.all(fresh >= 10)
        np.testing.assert_array_equal(state.live_ids, ids)
        assert int(info["replay_candidates"]) == CAP
    # 640 Bernoulli(0.5) draws, at most 8 granted per call: the mean is within a few
    # standard deviations of E[min(Bin(16, .5), 8)] / 16 ≈ 0.45.
    assert abs(np.mean(fracs) - 0.45) < 0.06


def _live_rows(state):
    live = np.asarray(state.live_ids)
    return live[live >= 0]


@SETTINGS
@given(st.lists(st.tuples(st.lists(st.booleans(), min_size=16, max_size=16), st.integers(0, 2**31 - 1)),
                min_size=1, max_size=12))
def test_no_two_lifetimes_in_flight_ever_share_a_level(main, steps):
    """Over random sequences of steps (some rows end, are reported, start over), the
    in-flight record never holds one id twice, and no replay hands out a level in flight."""
    state = main.init()
    state, levels, _, ids, _ = main.hand_out(jax.random.PRNGKey(0), state)
    held = (levels, ids)
    report = jax.jit(main.s.report_batch)
    for ending, seed in steps:
        ending = np.asarray(ending)
        key = jax.random.PRNGKey(seed)
        scores = jax.random.uniform(key, (16,))
        state, _ = report(state, held[0], scores, held[1], jnp.asarray(ending))
        before = set(np.asarray(state.live_ids)[~ending].tolist())
        state, new_levels, replayed, new_ids, _ = main.hand_out(key, state, jnp.asarray(ending))
        live = _live_rows(state)
        assert len(set(live.tolist())) == live.size
        assert not set(np.asarray(new_ids)[np.asarray(replayed)].tolist()) & before
        pick = lambda a, b: jnp.where(jnp.asarray(ending).reshape((16,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        held = (jax.tree.map(pick, new_levels, held[0]), jnp.where(jnp.asarray(ending), new_ids, held[1]))
        np.testing.assert_array_equal(state.live_ids, held[1])


def test_replays_are_distinct_and_fresh_levels_fill_the_shortfall():
    """Rank β = 0.1 puts nearly all replay mass on the top level, so the old sampler sent
    concurrent rows to one level. Now a replay never takes a level in flight, the
    replays of one call are distinct, and fresh levels fill the shortfall."""
    j = Jitted(plr.LevelSampler(capacity=CAP, replay_prob=1.0, temperature=0.1, staleness_coef=0.0), n=4)
    state = make_state([5.0, 4.0, 3.0, 2.0, 0.0, 0.0, 0.0, 0.0], [True] * 4 + [False] * 4, [0] * CAP, 0)
    # Rows 0..3 hold levels 0, 1, 2 and a fresh level 9; rows 2 and 3 start over.
    state = state.replace(live_ids=jnp.array([0, 1, 2, 9], jnp.int32))
    rows = jnp.arange(4, dtype=jnp.int32)
    for seed in range(20):
        out, _, replayed, ids, info = j.hand_out_rows(jax.random.PRNGKey(seed), state, rows, jnp.array([False, False, True, True]))
        replayed, ids = np.asarray(replayed), np.asarray(ids)
        # Levels 0 and 1 stay in flight: only 2 and 3 may be replayed, each once.
        assert int(info["replay_candidates"]) == 2 and replayed.sum() == 2
        assert sorted(ids[2:].tolist()) == [2, 3] and not replayed[:2].any()
        np.testing.assert_array_equal(out.live_ids, [0, 1, *ids[2:]])
    # P over the candidates (ranks 3 and 4 of the buffer): ∝ (3^-10, 4^-10), 1/Σp² ≈ 1.11.
    p = np.array([3.0**-10, 4.0**-10]) / (3.0**-10 + 4.0**-10)
    assert float(info["replay_effective_levels"]) == pytest.approx(1 / np.sum(p**2), rel=1e-4)
    # Three rows start over but only two levels are eligible: one fresh level fills in.
    out, _, replayed, ids, _ = j.hand_out_rows(jax.random.PRNGKey(0), state, rows, jnp.array([False, True, True, True]))
    replayed, ids = np.asarray(replayed), np.asarray(ids)
    assert replayed.sum() == 3 and set(ids[replayed].tolist()) == {1, 2, 3}  # row 1's level left flight too
    # Only level 2 stored and out of flight, two rows want a replay: one gets it, the
    # other a fresh level (id next_id = 8).
    state = state.replace(filled=jnp.arange(CAP) < 3, ids=jnp.where(jnp.arange(CAP) < 3, jnp.arange(CAP), -1))
    out, _, replayed, ids, info = j.hand_out_rows(jax.random.PRNGKey(0), state, rows, jnp.array([False, False, True, True]))
    replayed, ids = np.asarray(replayed), np.asarray(ids)
    assert int(info["replay_candidates"]) == 1 and replayed.tolist() == [False, False, True, False]
    assert ids[2:].tolist() == [2, 8] and int(out.next_id) == 9


def test_scores_of_replayed_levels_update(main):
    state = main.init()
    for k in range(CAP):
        state, _ = main.insert(state, tiny_level(k), float(k), 100 + k)
    state, levels, replayed, ids, _ = main.hand_out(jax.random.PRNGKey(0), state)
    replayed, ids = np.asarray(replayed), np.asarray(ids)
    assert replayed.any()
    slots = np.array([int(np.flatnonzero(np.asarray(state.ids) == i)[0]) if r else -1 for i, r in zip(ids, replayed)])
    new_scores = jnp.arange(16.0) + 50.0
    state2, out = jax.jit(main.s.report_batch)(state, levels, new_scores, ids, jnp.asarray(replayed))
    for row in np.flatnonzero(replayed):
        assert int(out[row]) == slots[row]
        assert float(state2.scores[slots[row]]) == float(new_scores[row])
    untouched = np.setdiff1d(np.arange(CAP), slots[replayed])
    np.testing.assert_array_equal(state2.scores[untouched], state.scores[untouched])


def test_evicted_replay_is_reoffered_with_its_id():
    j = Jitted(plr.LevelSampler(capacity=2))
    state = j.init()
    state, _ = j.insert(state, tiny_level(1), 1.0, 1)
    state, _ = j.insert(state, tiny_level(2), 2.0, 2)
    # Level 1 is out on a replay while a better level evicts it.
    state, slot = j.insert(state, tiny_level(3), 5.0, 3)
    assert int(slot) == 0 and contents(state) == [3, 2]
    state, ok = j.update_score(state, 0, 9.0, 1)
    assert not bool(ok) and float(state.scores[0]) == 5.0  # did not clobber level 3
    state, slot = j.report(state, tiny_level(1), 9.0, 1)
    assert int(slot) == 1 and contents(state) == [3, 1] and int(state.ids[1]) == 1


def test_gridworld_levels_round_trip_and_deduplicate():
    sampler = plr.LevelSampler(capacity=4, replay_prob=1.0)
    gen = jax.jit(jax.vmap(sample_level))(jax.random.split(jax.random.PRNGKey(0), 3))
    state = sampler.init(jax.tree.map(lambda x: x[0], gen))
    report = jax.jit(sampler.report_batch)
    state, slots = report(state, gen, jnp.array([1.0, 2.0, 3.0]), jnp.arange(3))
    np.testing.assert_array_equal(slots, [0, 1, 2])
    for i in range(3):
        got = plr.get_level(state, i)
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b), got, jax.tree.map(lambda x: x[i], gen))
    # The same level under another id is recognised by contents and only updated.
    state, slots = report(state, gen, jnp.array([7.0, 7.0, 7.0]), jnp.arange(3) + 10)
    np.testing.assert_array_equal(slots, [0, 1, 2])
    assert int(plr.num_filled(state)) == 3
    np.testing.assert_array_equal(state.ids[:3], [0, 1, 2])
    # A level differing in a single field is a different level.
    changed = jax.tree.map(lambda x: x[0], gen).replace(lifetime=gen.lifetime[0] + 1)
    assert not np.asarray(plr.level_matches(state.levels, changed)).any()
    state = state.replace(live_ids=jnp.full(5, -1, jnp.int32))
    sample = jax.jit(lambda k, s: sampler.hand_out(k, s, sample_level, jnp.arange(5), jnp.ones(5, bool)))
    state, levels, replayed, ids, _ = sample(jax.random.PRNGKey(1), state)
    # Five rows want a replay, three levels are stored: three distinct replays, two fresh.
    assert np.asarray(replayed).sum() == 3 and set(np.asarray(ids)[np.asarray(replayed)]) == {0, 1, 2}


def test_ties_keep_incumbents_and_evict_the_stalest(small):
    state = small.init()
    for k in range(4):
        state, _ = small.insert(state, tiny_level(k), 1.0, k)
    state, _ = small.update_score(state, 0, 1.0, 0)  # slot 0 is now the freshest
    state, slot = small.insert(state, tiny_level(7), 1.0, 7)
    assert int(slot) == -1  # an equal score does not displace anyone
    state, slot = small.insert(state, tiny_level(8), 2.0, 8)
    assert int(slot) == 1  # among the tied lowest, the stalest leaves (slot 1, not slot 0)
    assert contents(state) == [0, 8, 2, 3]


@pytest.mark.parametrize("rank_among", ["stored", "eligible"])
def test_the_replay_ranks_among_stored_or_eligible_levels(rank_among):
    """Four stored levels scored 4, 3, 2, 1, equally stale; the top one is in flight. At
    β = 0.1 and ρ = 0.1: ranked among the eligible three, the best of them has rank 1 and
    the staleness term exactly ρ; ranked among all four, then renormalised, ranks 2–4 are
    nearly flat and staleness decides (docs/studies/curriculum_defaults.md, "Where the replay ranks its levels")."""
    sampler = plr.LevelSampler(capacity=4, temperature=0.1, staleness_coef=0.1, rank_among=rank_among)
    state = sampler.init(tiny_level(0), num_lifetimes=1).replace(
        scores=jnp.array([4.0, 3.0, 2.0, 1.0]), filled=jnp.ones(4, bool), ids=jnp.arange(4, dtype=jnp.int32),
        last_played=jnp.zeros(4, jnp.int32), episode_count=jnp.int32(10), live_ids=jnp.array([0], jnp.int32))
    got = np.asarray(sampler.replay_distribution(state), np.float64)
    if rank_among == "eligible":
        p_s = np.array([1, 2.0 ** -10, 3.0 ** -10]) / (1 + 2.0 ** -10 + 3.0 ** -10)
        want = 0.9 * p_s + 0.1 / 3
    else:
        p_s = np.array([2.0 ** -10, 3.0 ** -10, 4.0 ** -10]) / (1 + 2.0 ** -10 + 3.0 ** -10 + 4.0 ** -10)
        want = (0.9 * p_s + 0.1 / 4) / (0.9 * p_s + 0.1 / 4).sum()
    np.testing.assert_allclose(got, [0.0, *want], rtol=1e-5, atol=1e-7)
    assert (got[1] > 0.9) == (rank_among == "eligible")


def test_an_unknown_rank_among_is_refused():
    with pytest.raises(ValueError, match="rank_among"):
        plr.LevelSampler(rank_among="all")
