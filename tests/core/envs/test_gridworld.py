"""Grid-World dynamics, observations, the random level distribution and the handcrafted levels."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.envs import gridworld as gw
from groove_core.envs.gridworld import MAX_CELLS, MAX_OBJECTS, MAX_SIZE, NUM_MASKS, EnvState, GridWorld, Level
from groove_core.envs.levels import (
    HANDCRAFTED_LIFETIME,
    HANDCRAFTED_SPECS,
    LevelDistribution,
    handcrafted_level,
    parse_level,
    sample_level,
    stack_levels,
)

UP, DOWN, LEFT, RIGHT, STAY = range(5)


def cell(r, c):
    return r * MAX_SIZE + c


def make_level(height, width, start, objects, max_steps=100, walls=(), pad_p_respawn=0.0):
    """A Level from (row, col) coordinates; objects are (row, col, reward, p_term, p_respawn).

    ``pad_p_respawn`` puts a respawn probability on the padding objects, which must
    still never appear.
    """
    wall_mask = np.zeros(MAX_CELLS, bool)
    for rc in walls:
        wall_mask[cell(*rc)] = True
    pad = MAX_OBJECTS - len(objects)
    col = lambda i, fill=0.0: np.array([o[i] for o in objects] + [fill] * pad, np.float32)  # noqa: E731
    return Level(
        height=jnp.int32(height),
        width=jnp.int32(width),
        walls=jnp.asarray(wall_mask),
        start=jnp.int32(cell(*start)),
        obj_cell=jnp.asarray([cell(*o[:2]) for o in objects] + [0] * pad, jnp.int32),
        obj_valid=jnp.arange(MAX_OBJECTS) < len(objects),
        obj_reward=jnp.asarray(col(2)),
        obj_p_terminate=jnp.asarray(col(3)),
        obj_p_respawn=jnp.asarray(col(4, pad_p_respawn)),
        max_steps=jnp.int32(max_steps),
        lifetime=jnp.int32(1),
    )


def at(level, r, c, present=None, t=0):
    present = level.obj_valid if present is None else jnp.asarray(present)
    return EnvState(cell=jnp.int32(cell(r, c)), present=present, t=jnp.int32(t), episode_return=jnp.float32(0))


@pytest.fixture(scope="module")
def step():
    return jax.jit(gw.step)


@pytest.fixture(scope="module")
def many_steps():
    """One step from the same state under ``n`` different keys."""

    def run(key, state, action, level, n):
        keys = jax.random.split(key, n)
        return jax.vmap(gw.step, in_axes=(0, None, None, None))(keys, state, action, level)

    return jax.jit(run, static_argnums=4)


def binomial_ok(successes, n, p, sigmas=6.0):
    """A fraction within ``sigmas`` binomial standard deviations of p: a real bug is far off."""
    return abs(successes / n - p) <= sigmas * np.sqrt(p * (1 - p) / n)


# ---------------------------------------------------------------- movement


def test_moves_in_open_space(step):
    level = make_level(3, 5, (1, 2), [])
    key = jax.random.PRNGKey(0)
    want = {UP: (0, 2), DOWN: (2, 2), LEFT: (1, 1), RIGHT: (1, 3), STAY: (1, 2)}
    for a, rc in want.items():
        s, *_ = step(key, at(level, 1, 2), jnp.int32(a), level)
        assert int(s.cell) == cell(*rc), a


def test_edges_of_a_non_square_grid_block(step):
    # 3 rows × 5 columns: the bottom edge is row 2, the right edge column 4.
    level = make_level(3, 5, (0, 0), [])
    key = jax.random.PRNGKey(0)
    for r, c, a in [(0, 0, UP), (0, 0, LEFT), (2, 4, DOWN), (2, 4, RIGHT), (2, 0, DOWN), (0, 4, RIGHT)]:
        s, *_ = step(key, at(level, r, c), jnp.int32(a), level)
        assert int(s.cell) == cell(r, c), (r, c, a)
    s, *_ = step(key, at(level, 1, 4), jnp.int32(DOWN), level)
    assert int(s.cell) == cell(2, 4)


def test_walls_block(step):
    level = make_level(3, 3, (1, 1), [], walls=[(1, 2), (0, 1)])
    key = jax.random.PRNGKey(0)
    for a in (RIGHT, UP):
        s, *_ = step(key, at(level, 1, 1), jnp.int32(a), level)
        assert int(s.cell) == cell(1, 1)
    s, *_ = step(key, at(level, 1, 1), jnp.int32(LEFT), level)
    assert int(s.cell) == cell(1, 0)


# ---------------------------------------------------------------- objects


def test_collection_pays_and_removes_the_object(step):
    level = make_level(2, 3, (0, 0), [(0, 1, 0.7, 0.0, 0.0), (1, 2, -0.3, 0.0, 0.0)])
    key = jax.random.PRNGKey(0)
    s, r, done, _ = step(key, gw.reset(key, level), jnp.int32(RIGHT), level)
    assert float(r) == pytest.approx(0.7) and not bool(done)
    np.testing.assert_array_equal(np.asarray(s.present)[:2], [False, True])
    assert float(s.episode_return) == pytest.approx(0.7)
    # Gone: staying pays nothing; the other object pays its own reward.
    s, r, *_ = step(key, s, jnp.int32(STAY), level)
    assert float(r) == 0.0
    s, r, *_ = step(key, s, jnp.int32(RIGHT), level)
    s, r, *_ = step(key, s, jnp.int32(DOWN), level)
    assert float(r) == pytest.approx(-0.3)
    assert float(s.episode_return) == pytest.approx(0.4)


def test_collection_is_by_occupancy(step):
    # p_respawn 1: the object is back at once, so staying collects it every step (lava).
    level = make_level(2, 2, (0, 0), [(0, 1, -1.0, 0.0, 1.0)])
    key = jax.random.PRNGKey(0)
    s, r, *_ = step(key, gw.reset(key, level), jnp.int32(RIGHT), level)
    assert float(r) == -1.0 and bool(s.present[0])
    for k in range(3):
        s, r, *_ = step(jax.random.PRNGKey(k), s, jnp.int32(STAY), level)
        assert float(r) == -1.0


def test_termination_probability(many_steps):
    n, p = 20_000, 0.3
    level = make_level(2, 2, (0, 0), [(0, 1, 1.0, p, 0.0)])
    s, r, done, info = many_steps(jax.random.PRNGKey(1), gw.reset(None, level), jnp.int32(RIGHT), level, n)
    done, term = np.asarray(done), np.asarray(info["terminated"])
    np.testing.assert_array_equal(done, term)  # max_steps is far: every end is a termination
    assert np.all(np.asarray(r) == 1.0)
    assert binomial_ok(done.sum(), n, p), done.mean()
    # Ended episodes were reset; the rest sit on the object's cell.
    np.testing.assert_array_equal(np.asarray(s.cell), np.where(done, cell(0, 0), cell(0, 1)))
    assert np.all(np.asarray(info["episode_return"]) == 1.0)


def test_no_termination_without_collection(many_steps):
    level = make_level(2, 2, (0, 0), [(1, 1, 1.0, 1.0, 0.0)])
    _, r, done, _ = many_steps(jax.random.PRNGKey(2), gw.reset(None, level), jnp.int32(RIGHT), level, 1000)
    assert not np.any(np.asarray(done)) and np.all(np.asarray(r) == 0.0)


def test_respawn_probabilities_independent_and_include_the_collected_object(many_steps):
    n = 20_000
    # Object 0 is collected this step; objects 1 and 2 were already absent; 3 is present.
    level = make_level(
        3,
        3,
        (0, 0),
        [(0, 1, 1.0, 0.0, 0.2), (2, 2, 1.0, 0.0, 0.3), (2, 0, 1.0, 0.0, 0.6), (1, 1, 1.0, 0.0, 0.9)],
        pad_p_respawn=1.0,
    )
    present = np.zeros(MAX_OBJECTS, bool)
    present[[0, 3]] = True
    s, _, done, _ = many_steps(jax.random.PRNGKey(3), at(level, 0, 0, present), jnp.int32(RIGHT), level, n)
    assert not np.any(np.asarray(done))
    back = np.asarray(s.present)  # [n, MAX_OBJECTS]
    assert binomial_ok(back[:, 0].sum(), n, 0.2)
    assert binomial_ok(back[:, 1].sum(), n, 0.3)
    assert binomial_ok(back[:, 2].sum(), n, 0.6)
    assert binomial_ok((back[:, 1] & back[:, 2]).sum(), n, 0.18)  # independent
    assert np.all(back[:, 3])  # a present object stays
    assert not np.any(back[:, 4:])  # padding objects never appear


def test_time_limit_truncates_and_resets(step):
    level = make_level(2, 2, (0, 0), [(1, 1, 0.5, 1.0, 0.0)], max_steps=7)
    key = jax.random.PRNGKey(0)
    s = gw.reset(key, level)
    for t in range(1, 8):
        s, _, done, info = step(jax.random.PRNGKey(t), s, jnp.int32(RIGHT), level)
        assert bool(done) == (t == 7), t
    assert not bool(info["terminated"])
    assert int(s.t) == 0 and int(s.cell) == cell(0, 0)


def test_terminal_step_auto_resets(step):
    level = make_level(2, 2, (1, 0), [(1, 1, 0.5, 1.0, 0.0), (0, 0, 0.25, 0.0, 0.0)], max_steps=50)
    key = jax.random.PRNGKey(0)
    s, r, *_ = step(key, gw.reset(key, level), jnp.int32(UP), level)
    s, r, done, info = step(key, s, jnp.int32(DOWN), level)
    s, r, done, info = step(key, s, jnp.int32(RIGHT), level)
    assert bool(done) and bool(info["terminated"]) and float(r) == 0.5
    assert float(info["episode_return"]) == pytest.approx(0.75)
    fresh = gw.reset(key, level)
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(fresh)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---------------------------------------------------------------- observations


def test_tabular_observation_index():
    level = make_level(3, 3, (0, 0), [(0, 1, 1.0, 0.0, 0.0), (2, 2, -1.0, 0.0, 0.0), (1, 0, 1.0, 0.0, 0.0)])
    seen = set()
    for c in range(9):
        for bits in range(8):
            present = np.array([(bits >> k) & 1 for k in range(MAX_OBJECTS)], bool)
            idx = int(gw.observe_tabular(at(level, c // 3, c % 3, present), level))
            assert idx == cell(c // 3, c % 3) * NUM_MASKS + bits
            seen.add(idx)
    assert len(seen) == 72 and max(seen) < gw.NUM_TABULAR_STATES


def test_feature_observation_planes():
    level = make_level(3, 3, (0, 0), [(0, 1, 0.5, 0.0, 0.0), (2, 2, -1.0, 0.0, 0.0)], walls=[(1, 1)])
    present = np.zeros(MAX_OBJECTS, bool)
    present[1] = True
    obs = np.asarray(gw.observe_features(at(level, 2, 1, present), level))
    assert obs.shape == (gw.NUM_OBS_FEATURES,)
    agent, walls, objects = obs.reshape(3, MAX_CELLS)
    assert agent.sum() == 1 and agent[cell(2, 1)] == 1
    assert walls.sum() == 1 and walls[cell(1, 1)] == 1
    assert objects[cell(2, 2)] == -1.0 and objects[cell(0, 1)] == 0.0  # absent object: no plane
    assert np.count_nonzero(objects) == 1


def test_gridworld_env_interface():
    tab, feat = GridWorld(), GridWorld(observation="features")
    assert tab.observation_shape == () and tab.num_tabular_states == MAX_CELLS * NUM_MASKS
    assert feat.observation_shape == (gw.NUM_OBS_FEATURES,) and feat.num_tabular_states is None
    level = handcrafted_level("dense")
    s = tab.reset(jax.random.PRNGKey(0), level)
    assert tab.observe(s, level).dtype == tab.observation_dtype
    assert feat.observe(s, level).shape == feat.observation_shape
    assert int(tab.max_episode_steps(level)) == 500


# ---------------------------------------------------------------- batches of different levels


def test_vmapped_batch_of_different_levels_equals_per_level_stepping():
    levels = [sample_level(jax.random.PRNGKey(s)) for s in range(3)] + [handcrafted_level("sparse", 1)]
    # Short episodes so resets happen within the rollout.
    levels = [lv.replace(max_steps=jnp.int32(m)) for lv, m in zip(levels, [5, 9, 13, 50])]

    def rollout(key, level):
        def body(state, key):
            k_a, k_s = jax.random.split(key)
            action = jax.random.randint(k_a, (), 0, gw.NUM_ACTIONS)
            state, r, done, _ = gw.step(k_s, state, action, level)
            return state, (state.cell, state.present, r, done)

        return jax.lax.scan(body, gw.reset(key, level), jax.random.split(key, 30))[1]

    keys = jax.random.split(jax.random.PRNGKey(4), len(levels))
    batched = jax.jit(jax.vmap(rollout))(keys, stack_levels(levels))
    single_fn = jax.jit(rollout)
    for i, lv in enumerate(levels):
        single = single_fn(keys[i], lv)
        for b, s in zip(batched, single):
            np.testing.assert_array_equal(np.asarray(b[i]), np.asarray(s))
    assert np.asarray(batched[3]).any()  # some episodes ended: resets were exercised


# ---------------------------------------------------------------- the random level distribution


@pytest.fixture(scope="module")
def random_levels():
    n = 400
    levels = jax.jit(jax.vmap(sample_level))(jax.random.split(jax.random.PRNGKey(0), n))
    return jax.tree.map(np.asarray, levels), n


def test_random_levels_cells_are_distinct_and_inside(random_levels):
    lv, n = random_levels
    for i in range(n):
        h, w = int(lv.height[i]), int(lv.width[i])
        k = int(lv.obj_valid[i].sum())
        walls = np.flatnonzero(lv.walls[i])
        objs = lv.obj_cell[i][: k]
        used = np.concatenate([walls, [lv.start[i]], objs])
        assert len(set(used.tolist())) == len(used), i
        assert np.all(used // MAX_SIZE < h) and np.all(used % MAX_SIZE < w), i
        assert np.array_equal(lv.obj_valid[i], np.arange(MAX_OBJECTS) < k), i  # valid objects first


def test_random_levels_respect_ranges(random_levels):
    lv, n = random_levels
    d = LevelDistribution()
    assert np.all(lv.height == lv.width)
    assert np.all((lv.height >= d.min_size) & (lv.height <= d.max_size))
    n_obj = lv.obj_valid.sum(-1)
    assert np.all((n_obj >= d.min_objects) & (n_obj <= d.max_objects))
    assert np.all(lv.walls.sum(-1) <= d.wall_cells)
    v = lv.obj_valid
    assert np.all(np.abs(lv.obj_reward[v]) <= 1.0) and np.all(lv.obj_reward[:, 0] >= 0.0)
    lo, hi = d.p_terminate_range
    assert np.all((lv.obj_p_terminate[v] >= lo * 0.999) & (lv.obj_p_terminate[v] <= hi * 1.001))
    lo, hi = d.p_respawn_range
    assert np.all((lv.obj_p_respawn[v] >= lo * 0.999) & (lv.obj_p_respawn[v] <= hi * 1.001))
    for field in ("obj_reward", "obj_p_terminate", "obj_p_respawn"):
        assert np.all(getattr(lv, field)[~v] == 0.0), field  # padding is inert
    assert np.all((lv.max_steps >= d.max_steps_range[0]) & (lv.max_steps <= d.max_steps_range[1]))
    assert np.all((lv.lifetime >= d.lifetime_range[0]) & (lv.lifetime <= d.lifetime_range[1]))
    # The draws cover their ranges: every size and object count, negative rewards, walls.
    assert set(lv.height.tolist()) == set(range(d.min_size, d.max_size + 1))
    assert set(n_obj.tolist()) == set(range(d.min_objects, d.max_objects + 1))
    assert (lv.obj_reward[v] < 0).any() and lv.walls.sum(-1).max() >= 10
    # Log-uniform max_steps: about half the mass below the geometric mean (~122).
    assert 0.35 < np.mean(lv.max_steps < np.sqrt(20 * 750)) < 0.65


def test_small_grids_keep_room_for_start_and_objects():
    d = LevelDistribution(min_size=2, max_size=2, wall_cells=0, min_objects=3, max_objects=3)
    d.validate()
    lv = jax.vmap(lambda k: sample_level(k, d))(jax.random.split(jax.random.PRNGKey(1), 50))
    assert np.all(np.asarray(lv.walls.sum(-1)) == 0)
    cells = np.concatenate([np.asarray(lv.start)[:, None], np.asarray(lv.obj_cell)[:, :3]], axis=1)
    assert all(len(set(row)) == 4 for row in cells.tolist())


def test_wall_density_does_not_depend_on_size(random_levels):
    """15 wall cells over the padded 10×10 grid: a g×g level holds about 15·g²/100 walls
    (the public code's rule); the old rule drew a count independent of size (≈ 7 at 4×4
    and at 10×10)."""
    lv, _ = random_levels
    walls, size = lv.walls.sum(-1), lv.height
    for g in (4, 7, 10):
        expect = 15 * g * g / 100
        assert abs(walls[size == g].mean() - expect) < 0.15 * expect + 0.3, (g, walls[size == g].mean())
    assert np.all(walls[size == 10] == 15)


def _reachable_by_bfs(level) -> set:
    h, w = int(level.height), int(level.width)
    walls = np.asarray(level.walls).reshape(MAX_SIZE, MAX_SIZE)
    start = divmod(int(level.start), MAX_SIZE)
    seen, todo = {start}, [start]
    while todo:
        r, c = todo.pop()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            q = (r + dr, c + dc)
            if 0 <= q[0] < h and 0 <= q[1] < w and not walls[q] and q not in seen:
                seen.add(q)
                todo.append(q)
    return {r * MAX_SIZE + c for r, c in seen}


def test_every_object_is_reachable_from_the_start():
    """On 10,000 random levels every valid object sits on a free cell that the start
    reaches (checked against a plain BFS on the first 300), and start and objects are
    distinct."""
    from groove_core.envs.levels import reachable

    n = 10_000
    lv = jax.device_get(jax.jit(jax.vmap(sample_level))(jax.random.split(jax.random.PRNGKey(5), n)))
    region = np.asarray(jax.jit(jax.vmap(reachable))(lv.walls, lv.start, lv.height, lv.width))
    valid = np.asarray(lv.obj_valid)
    cells = np.asarray(lv.obj_cell)
    assert np.all(region[np.arange(n)[:, None].repeat(MAX_OBJECTS, 1)[valid], cells[valid]])
    assert np.all(~np.asarray(lv.walls)[np.arange(n), lv.start])
    for i in range(300):
        level = jax.tree.map(lambda a: a[i], lv)
        bfs = _reachable_by_bfs(level)
        assert set(np.flatnonzero(region[i]).tolist()) == bfs
        assert set(cells[i][valid[i]].tolist()) <= bfs - {int(level.start)}
        assert len(set(cells[i][valid[i]].tolist())) == valid[i].sum()
    # Walls do cut levels: some levels have cells the start cannot reach.
    rows, cols = np.arange(MAX_CELLS) // MAX_SIZE, np.arange(MAX_CELLS) % MAX_SIZE
    inside = (rows[None] < lv.height[:, None]) & (cols[None] < lv.width[:, None]) & ~np.asarray(lv.walls)
    assert (inside & ~region).any(axis=1).mean() > 0.01


def test_handcrafted_walls_are_the_public_codes():
    from groove_core.envs.levels import handcrafted_level

    def grid(name):
        lv = handcrafted_level(name, 0)
        return np.asarray(lv.walls).reshape(MAX_SIZE, MAX_SIZE)[: int(lv.height), : int(lv.width)]

    longer = grid("longer")
    assert longer.shape == (9, 9)
    assert {tuple(x) for x in np.argwhere(longer)} == {(r, 4) for r in range(9) if r not in (1, 7)}
    ld = grid("long_dense")
    want = {(r, 5) for r in range(11) if r not in (0, 7)} | {(4, c) for c in range(11) if c not in (2, 8)}
    assert {tuple(x) for x in np.argwhere(ld)} == want and ld[4, 5]
    for name in ("dense", "sparse", "long"):
        assert not grid(name).any()
    for seed in range(8):  # start and objects never on a wall, and reachable
        for name in ("longer", "long_dense"):
            lv = handcrafted_level(name, seed)
            cells = np.asarray(lv.obj_cell)[np.asarray(lv.obj_valid)]
            assert set(cells.tolist()) <= _reachable_by_bfs(lv) - {int(lv.start)}


@pytest.mark.parametrize(
    "bad",
    [
        dict(min_size=1),
        dict(max_size=14),
        dict(min_objects=0),
        dict(max_objects=9),
        dict(wall_cells=-1),
        dict(wall_cells=101),
        dict(min_size=2, max_objects=4),
        dict(p_terminate_range=(0.0, 1.0)),
        dict(p_respawn_range=(0.2, 0.1)),
        dict(max_steps_range=(0, 10)),
        dict(lifetime_range=(10, 5)),
    ],
)
def test_distribution_validation_rejects_impossible_ranges(bad):
    with pytest.raises(ValueError):
        LevelDistribution(**bad).validate()


# ---------------------------------------------------------------- handcrafted levels and parsing


@pytest.mark.parametrize("name", list(HANDCRAFTED_SPECS))
def test_handcrafted_levels_match_their_specs(name):
    size, objects, max_steps = HANDCRAFTED_SPECS[name]
    lv = jax.tree.map(np.asarray, handcrafted_level(name, 0))
    n = len(objects)
    assert lv.height == size and lv.width == size and lv.max_steps == max_steps
    assert lv.lifetime == HANDCRAFTED_LIFETIME and lv.walls.any() == (name in ("longer", "long_dense"))
    assert lv.obj_valid.sum() == n
    np.testing.assert_allclose(lv.obj_reward[:n], [o[0] for o in objects])
    np.testing.assert_allclose(lv.obj_p_terminate[:n], [o[1] for o in objects])
    np.testing.assert_allclose(lv.obj_p_respawn[:n], [o[2] for o in objects])
    used = [int(lv.start)] + lv.obj_cell[:n].tolist()
    assert len(set(used)) == n + 1
    assert all(c // MAX_SIZE < size and c % MAX_SIZE < size for c in used)


def test_handcrafted_table_is_the_papers():
    # The appendix table (REFERENCE.md), written out independently of levels.py.
    want = {
        "dense": (11, 4, 500),
        "sparse": (13, 2, 50),
        "long": (11, 4, 1000),
        "longer": (9, 7, 2000),
        "long_dense": (11, 4, 2000),
    }
    assert {k: (s, len(o), m) for k, (s, o, m) in HANDCRAFTED_SPECS.items()} == want
    assert HANDCRAFTED_SPECS["longer"][1] == [(1.0, 0.1, 0.01)] * 2 + [(-1.0, 0.8, 1.0)] * 5


def test_handcrafted_layout_seed():
    a, b, c = (handcrafted_level("dense", s) for s in (0, 0, 1))
    assert int(a.start) == int(b.start) and np.array_equal(a.obj_cell, b.obj_cell)
    assert int(a.start) != int(c.start) or not np.array_equal(a.obj_cell, c.obj_cell)


def test_parse_level():
    def same(x, y):
        return all(np.array_equal(np.asarray(p), np.asarray(q)) for p, q in zip(jax.tree.leaves(x), jax.tree.leaves(y)))

    assert same(parse_level("random", 5), sample_level(jax.random.PRNGKey(5)))
    assert same(parse_level("random:7"), sample_level(jax.random.PRNGKey(7)))
    assert same(parse_level("long", 3), handcrafted_level("long", 3))
    assert not same(parse_level("random", 5), parse_level("random", 6))


@pytest.mark.parametrize("spec, words", [("random:x", "random:SEED"), ("random:", "random:SEED"), ("nope", "dense")])
def test_parse_level_errors(spec, words):
    with pytest.raises(ValueError, match=words):
        parse_level(spec)
