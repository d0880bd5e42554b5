"""Perfect mazes: every free cell reachable, exactly one path between any two (a tree)."""

import numpy as np
import pytest

from groove_core.envs.gridworld import MAX_OBJECTS, MAX_SIZE
from groove_core.envs.levels import reachable
from groove_core.envs.mazes import MAZE_LIFETIME, carve, maze_level
from groove_core.evaluation import suites


@pytest.mark.parametrize("seed", range(6))
def test_a_maze_is_a_spanning_tree_of_its_odd_cells(seed):
    walls = carve(13, np.random.default_rng(seed))
    free = ~walls
    assert free[1::2, 1::2].all() and walls[0].all() and walls[:, 0].all() and walls[-1].all()
    # A tree: free cells = free 4-neighbour pairs + 1, and all connected.
    edges = int((free[:, :-1] & free[:, 1:]).sum() + (free[:-1] & free[1:]).sum())
    assert edges == int(free.sum()) - 1
    lv = maze_level(seed)
    region = np.asarray(reachable(lv.walls, lv.start, lv.height, lv.width))
    assert region.sum() == (~np.asarray(lv.walls).reshape(MAX_SIZE, MAX_SIZE)).sum()


def test_maze_levels_follow_their_spec_and_are_fixed_by_seed():
    for i in range(16):
        lv = suites.gridworld_level(suites.maze_name(i))
        n = int(np.asarray(lv.obj_valid).sum())
        assert 1 <= n <= 3 and 100 <= int(lv.max_steps) <= 250 and int(lv.lifetime) == MAZE_LIFETIME
        r = np.asarray(lv.obj_reward)[:n]
        assert ((r >= 0) & (r <= 1)).all() and np.all(np.asarray(lv.obj_reward)[n:MAX_OBJECTS] == 0)
        assert 0.01 <= np.asarray(lv.obj_p_terminate)[:n].min() and np.asarray(lv.obj_p_respawn)[:n].max() <= 0.1
    a, b = maze_level(3), maze_level(3)
    assert np.array_equal(np.asarray(a.walls), np.asarray(b.walls)) and int(a.start) == int(b.start)
    assert not np.array_equal(np.asarray(maze_level(4).walls), np.asarray(a.walls))
    assert suites.get_suite("gridworld").resolve_envs(["maze_000", "maze_015"], 3) == ("maze_000", "maze_015")


def test_maze_sets_and_their_one_axis_variants():
    from groove_core.evaluation import level_sets

    old, fresh = suites.gridworld_level("maze_003"), suites.gridworld_level("maze_g1_003")
    # Generator 0 is the first campaign's set, unchanged; generator 1 shares no maze with it.
    np.testing.assert_array_equal(np.asarray(old.walls), np.asarray(maze_level(3).walls))
    assert not np.array_equal(np.asarray(old.walls), np.asarray(fresh.walls))
    small = suites.gridworld_level("maze7_g1_003")
    assert int(small.height) == int(small.width) == 7
    assert not np.asarray(small.walls).reshape(13, 13)[:7, :7].all()
    open_ = suites.gridworld_level("openmaze_g1_003")
    grid = np.asarray(open_.walls).reshape(13, 13)
    assert not grid.any() and int(open_.height) == 13  # the whole 13×13 is free
    for field in ("start", "obj_cell", "obj_valid", "obj_reward", "max_steps", "lifetime"):
        np.testing.assert_array_equal(np.asarray(getattr(open_, field)), np.asarray(getattr(fresh, field)))
    short = suites.gridworld_level("maze150_g1_003")
    assert int(short.lifetime) == 150 and int(fresh.lifetime) == MAZE_LIFETIME
    np.testing.assert_array_equal(np.asarray(short.walls), np.asarray(fresh.walls))
    gw = suites.get_suite("gridworld")
    assert gw.resolve_envs(["maze_g1:3"]) == ("maze_g1_000", "maze_g1_001", "maze_g1_002")
    assert level_sets.maze_parts("openmaze_g1_007") == ("openmaze", 1, 7)
    assert level_sets.maze_parts("maze_x") is None
    with pytest.raises(ValueError, match="maze set"):
        gw.resolve_envs(["maze_g1:zero"])
