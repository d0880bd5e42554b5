"""PNG rendering of levels and rollouts: files written, sized to the grid, and showing what they should."""

from __future__ import annotations

from xml.etree import ElementTree

import numpy as np
import pytest
from PIL import Image

from groove_core.envs import render
from groove_core.envs.gridworld import MAX_SIZE
from groove_core.envs.levels import HANDCRAFTED_SPECS, handcrafted_level, parse_level, stack_levels


def pixels(img):
    return np.asarray(img.convert("RGB"), np.int32)


def centre_px(cell):
    x, y = render._centre(cell)
    return int(y), int(x)


def reddish(a):
    return (a[..., 0] > 150) & (a[..., 1] < 120) & (a[..., 2] < 120)


def greenish(a):
    return (a[..., 1] > 130) & (a[..., 0] < 100) & (a[..., 2] < 110)


@pytest.mark.parametrize("name", list(HANDCRAFTED_SPECS))
def test_render_handcrafted_level_writes_a_png(tmp_path, name):
    out = tmp_path / f"{name}.png"
    img = render.render_level(handcrafted_level(name, 0), out)
    assert out.stat().st_size > 2000
    back = Image.open(out)
    assert back.format == "PNG" and back.size == img.size
    size = HANDCRAFTED_SPECS[name][0]
    assert img.size[0] == max(2 * render.MARGIN + size * render.CELL, 380)
    assert img.size[1] > size * render.CELL
    a = pixels(back)
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 20  # text, grid, objects: not blank
    rewards = [o[0] for o in HANDCRAFTED_SPECS[name][1]]
    assert greenish(a).any() == any(r > 0 for r in rewards)
    assert reddish(a).any() == any(r < 0 for r in rewards)
    # At 150 dpi, as every figure, and an SVG of the same picture beside it.
    assert tuple(round(d) for d in back.info["dpi"]) == (150, 150)
    svg = ElementTree.parse(out.with_suffix(".svg")).getroot()
    assert (int(svg.get("width")), int(svg.get("height"))) == img.size
    texts = [t.text for t in svg.iter("{http://www.w3.org/2000/svg}text")]
    assert "S" in texts and {f"{r:+.2f}" for r in rewards} <= set(texts)


def test_the_key_names_walls_only_on_a_level_that_has_them():
    def key(level):
        (text,) = [sh[2] for sh in render._scene(level, "t")[1] if sh[0] == "text" and sh[2].startswith("S start")]
        return text

    walled, open_level = parse_level("random", 3), handcrafted_level("dense", 0)
    assert np.asarray(walled.walls).any() and not np.asarray(open_level.walls).any()
    assert key(walled) == "S start, dark wall" and key(open_level) == "S start"


def test_render_without_path_returns_an_image_only(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    img = render.render_level(handcrafted_level("sparse"))
    assert isinstance(img, Image.Image) and list(tmp_path.iterdir()) == []


def test_walls_start_and_objects_are_where_the_level_says():
    level = parse_level("random", 3)  # a walled 5×5 level
    a = pixels(render.render_level(level))
    walls = np.flatnonzero(np.asarray(level.walls))
    assert len(walls) > 0
    for c in walls:
        assert tuple(a[centre_px(c)]) == render._WALL
    floor = [c for c in range(MAX_SIZE * 5) if c % MAX_SIZE < 5 and c not in walls and c != int(level.start)]
    floor = [c for c in floor if c not in np.asarray(level.obj_cell)[np.asarray(level.obj_valid)]]
    for c in floor:
        assert tuple(a[centre_px(c)]) == render._FLOOR
    # The start's ring, left of its centre.
    y, x = centre_px(int(level.start))
    ring = a[y, x - render.CELL // 2 + 3 : x - render.CELL // 2 + 10]
    assert any(tuple(p) == render._START for p in ring)


def test_bigger_grids_give_bigger_pictures():
    small = render.render_level(handcrafted_level("longer")).size  # 9×9, 7 objects
    big = render.render_level(handcrafted_level("sparse")).size  # 13×13, 2 objects
    assert big[0] > small[0]


def test_render_rollout_heat_and_path(tmp_path):
    level = handcrafted_level("dense", 0)
    start = int(level.start)
    r, c = divmod(start, MAX_SIZE)
    # Walk along the start's row towards the middle, then an episode reset and a second walk.
    step = 1 if c < 5 else -1
    walk = [r * MAX_SIZE + c + step * i for i in range(4)]
    cells = walk + [start] + walk[:2]
    out = tmp_path / "roll.png"
    img = render.render_rollout(level, cells, out)
    assert out.stat().st_size > 2000
    plain, rolled = pixels(render.render_level(level)), pixels(img)
    assert rolled.shape == plain.shape
    changed = np.any(plain != rolled, axis=-1)
    assert changed.sum() > 500
    # A visited floor cell is tinted; a far unvisited one is untouched.
    y, x = centre_px(walk[2])
    assert tuple(rolled[y - 15, x - 15]) != render._FLOOR
    taken = set(cells) | set(np.asarray(level.obj_cell)[:4].tolist())
    far = next(
        rr * MAX_SIZE + cc
        for rr in range(11)
        for cc in range(11)
        if all(abs(rr - t // MAX_SIZE) + abs(cc - t % MAX_SIZE) >= 3 for t in taken)
    )
    y, x = centre_px(far)
    assert (rolled[y - 20 : y + 20, x - 20 : x + 20] == plain[y - 20 : y + 20, x - 20 : x + 20]).all()
    # The path's orange shows, and the last position gets a dot.
    orange = (rolled[..., 0] > 200) & (rolled[..., 1] > 110) & (rolled[..., 1] < 190) & (rolled[..., 2] < 110)
    assert orange.sum() > 100
    y, x = centre_px(cells[-1])
    assert tuple(rolled[y, x]) == render._PATH


def test_render_refuses_a_batch():
    batch = stack_levels([handcrafted_level("dense", 0), handcrafted_level("dense", 1)])
    with pytest.raises(ValueError, match="one level"):
        render.render_level(batch)
