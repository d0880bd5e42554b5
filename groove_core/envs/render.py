"""Pictures of Grid-World levels and rollouts, PNG and SVG (host side: numpy and PIL, no jit).

Objects are green when rewarding and red when punishing, stronger for larger |reward|;
each carries its index and reward, and a legend under the grid lists every object's
reward, termination and respawn probability. A rollout adds a visit heat map and the
path taken, broken where the episode reset. One list of shapes is drawn by both writers,
so the SVG is the PNG's picture.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from groove_core.envs.gridworld import MAX_SIZE, Level

CELL = 48  # pixels per grid cell
DPI = 150  # what the PNGs say they are, as the matplotlib figures
MARGIN = 16
_TITLE = 28
_LEGEND_LINE = 18
_BG = (255, 255, 255)
_FLOOR = (246, 246, 242)
_GRID = (200, 200, 195)
_WALL = (60, 60, 66)
_START = (30, 90, 200)
_PATH = (235, 140, 20)
_TEXT = (20, 20, 20)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow built without FreeType: fixed-size bitmap font
        return ImageFont.load_default()


def _host(level: Level) -> dict[str, np.ndarray]:
    """The level's fields as numpy; a batched level is refused (pick one first)."""
    fields = {k: np.asarray(getattr(level, k)) for k in level.__dataclass_fields__}
    if fields["height"].ndim != 0:
        raise ValueError("render one level at a time, not a batch")
    return fields


def _object_colour(reward: float) -> tuple[int, int, int]:
    strength = min(abs(reward), 1.0) * 0.75 + 0.25  # faint rewards stay visible
    target = (40, 160, 60) if reward > 0 else (200, 40, 40) if reward < 0 else (150, 150, 150)
    return tuple(int(round(255 + (t - 255) * strength)) for t in target)


def _box(row: int, col: int, inset: int = 0) -> tuple[int, int, int, int]:
    x0, y0 = MARGIN + col * CELL, _TITLE + row * CELL
    return (x0 + inset, y0 + inset, x0 + CELL - inset, y0 + CELL - inset)


def _centre(cell: int) -> tuple[float, float]:
    row, col = divmod(int(cell), MAX_SIZE)
    return (MARGIN + (col + 0.5) * CELL, _TITLE + (row + 0.5) * CELL)


def _scene(level: Level, title: str, heat: np.ndarray | None = None, paths=()) -> tuple[tuple[int, int], list]:
    """The level picture as ``(size, shapes)``, drawn in order by either backend.

    ``heat`` (float [MAX_CELLS] in [0, 1]) tints visited floor cells; ``paths`` (lists of
    pixel points) are drawn half-transparent over the floor and under the objects, so
    the objects' labels stay readable. Shapes: ``("rect", box, fill, outline, radius)``,
    ``("ellipse", box, fill, outline, width)``, ``("text", xy, text, fill, size, centred)``,
    ``("line", points, colour, alpha, width)``.
    """
    lv = _host(level)
    h, w = int(lv["height"]), int(lv["width"])
    objects = [k for k in range(len(lv["obj_valid"])) if lv["obj_valid"][k]]
    width = max(2 * MARGIN + w * CELL, 380)
    height = _TITLE + h * CELL + MARGIN + _LEGEND_LINE * (len(objects) + 1) + MARGIN
    shapes: list = [("text", (MARGIN, 6), title, _TEXT, 14, False)]
    walls = False
    for r in range(h):
        for c in range(w):
            cell = r * MAX_SIZE + c
            walls |= bool(lv["walls"][cell])
            fill = _WALL if lv["walls"][cell] else _FLOOR
            if heat is not None and not lv["walls"][cell] and heat[cell] > 0:
                a = 0.15 + 0.85 * float(heat[cell])  # any visit shows
                fill = tuple(int(round(f + (t - f) * a)) for f, t in zip(_FLOOR, (120, 170, 235)))
            shapes.append(("rect", _box(r, c), fill, _GRID, 0))
    shapes += [("line", points, _PATH, 170, 3) for points in paths if len(points) > 1]

    for k in objects:
        row, col = divmod(int(lv["obj_cell"][k]), MAX_SIZE)
        reward = float(lv["obj_reward"][k])
        shapes.append(("rect", _box(row, col, 7), _object_colour(reward), _TEXT, 6))
        x0, y0, x1, y1 = _box(row, col)
        shapes.append(("text", ((x0 + x1) / 2, y0 + 16), str(k), _TEXT, 14, True))
        shapes.append(("text", ((x0 + x1) / 2, y0 + 32), f"{reward:+.2f}", _TEXT, 11, True))

    srow, scol = divmod(int(lv["start"]), MAX_SIZE)
    shapes.append(("ellipse", _box(srow, scol, 5), None, _START, 3))
    shapes.append(("text", _centre(int(lv["start"])), "S", _START, 20, True))

    y = _TITLE + h * CELL + MARGIN
    columns = (MARGIN + 16, MARGIN + 56, MARGIN + 116, MARGIN + 176)  # proportional font: fixed x
    heads = ("obj", "reward", "p_term", "p_respawn")
    shapes += [("text", (x, y), head, _TEXT, 11, False) for x, head in zip(columns, heads)]
    # The key names only what the picture shows.
    shapes.append(("text", (MARGIN + 250, y), "S start, dark wall" if walls else "S start", _TEXT, 11, False))
    for k in objects:
        y += _LEGEND_LINE
        swatch = (MARGIN, y + 2, MARGIN + 10, y + 12)
        shapes.append(("rect", swatch, _object_colour(float(lv["obj_reward"][k])), None, 0))
        cells = (
            str(k),
            f"{float(lv['obj_reward'][k]):+.3f}",
            f"{float(lv['obj_p_terminate'][k]):.3f}",
            f"{float(lv['obj_p_respawn'][k]):.4f}",
        )
        shapes += [("text", (x, y), text, _TEXT, 11, False) for x, text in zip(columns, cells)]
    return (width, height), shapes


def _to_image(size, shapes) -> Image.Image:
    img = Image.new("RGB", size, _BG)
    draw = ImageDraw.Draw(img)
    layer = None  # the half-transparent lines drawn since the last opaque shape
    for kind, *args in shapes:
        if kind == "line":
            points, colour, alpha, width = args
            layer = layer or Image.new("RGBA", img.size, (0, 0, 0, 0))
            ImageDraw.Draw(layer).line(points, fill=colour + (alpha,), width=width, joint="curve")
            continue
        if layer is not None:
            # Composited once for a run of lines, so what is under them shows through and
            # where a path crosses itself it is not darker.
            img, layer = Image.alpha_composite(img.convert("RGBA"), layer).convert("RGB"), None
            draw = ImageDraw.Draw(img)
        if kind == "rect":
            box, fill, outline, radius = args
            if radius:
                draw.rounded_rectangle(box, radius=radius, fill=fill, outline=outline)
            else:
                draw.rectangle(box, fill=fill, outline=outline)
        elif kind == "ellipse":
            box, fill, outline, width = args
            draw.ellipse(box, fill=fill, outline=outline, width=width)
        else:
            xy, text, fill, size_pt, centred = args
            draw.text(xy, text, fill=fill, font=_font(size_pt), anchor="mm" if centred else None)
    if layer is not None:
        img = Image.alpha_composite(img.convert("RGBA"), layer).convert("RGB")
    return img


def _rgb(colour) -> str:
    return "none" if colour is None else "#{:02x}{:02x}{:02x}".format(*colour)


def _to_svg(size, shapes) -> str:
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size[0]}" height="{size[1]}" '
           f'viewBox="0 0 {size[0]} {size[1]}" font-family="DejaVu Sans, sans-serif">',
           f'<rect width="100%" height="100%" fill="{_rgb(_BG)}"/>']
    for kind, *args in shapes:
        if kind == "rect":
            (x0, y0, x1, y1), fill, outline, radius = args
            out.append(f'<rect x="{x0}" y="{y0}" width="{x1 - x0}" height="{y1 - y0}" rx="{radius}" '
                       f'fill="{_rgb(fill)}" stroke="{_rgb(outline)}"/>')
        elif kind == "ellipse":
            (x0, y0, x1, y1), fill, outline, width = args
            out.append(f'<ellipse cx="{(x0 + x1) / 2}" cy="{(y0 + y1) / 2}" rx="{(x1 - x0) / 2}" ry="{(y1 - y0) / 2}" '
                       f'fill="{_rgb(fill)}" stroke="{_rgb(outline)}" stroke-width="{width}"/>')
        elif kind == "text":
            (x, y), text, fill, size_pt, centred = args
            place = 'text-anchor="middle" dominant-baseline="central"' if centred else 'dominant-baseline="hanging"'
            out.append(f'<text x="{x}" y="{y}" font-size="{size_pt}" fill="{_rgb(fill)}" {place}>{escape(text)}</text>')
        else:
            points, colour, alpha, width = args
            pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in points)
            out.append(f'<polyline points="{pts}" fill="none" stroke="{_rgb(colour)}" '
                       f'stroke-opacity="{alpha / 255:.3f}" stroke-width="{width}" stroke-linejoin="round"/>')
    return "\n".join(out + ["</svg>"]) + "\n"


def _title(level: Level, extra: str = "") -> str:
    lv = _host(level)
    size = f"{int(lv['height'])}x{int(lv['width'])} grid"
    return f"{size}, {int(lv['obj_valid'].sum())} objects, max_steps {int(lv['max_steps'])}{extra}"


def _finish(size, shapes, path: str | Path | None) -> Image.Image:
    """The picture; with ``path``, written there as a PNG (marked 150 dpi, as every other
    figure) and beside it as an SVG of the same shapes."""
    img = _to_image(size, shapes)
    if path is not None:
        img.save(path, format="PNG", dpi=(DPI, DPI))
        Path(path).with_suffix(".svg").write_text(_to_svg(size, shapes))
    return img


def render_level(level: Level, path: str | Path | None = None, title: str | None = None) -> Image.Image:
    """Picture of one level; also written as PNG (and SVG beside it) to ``path`` when given."""
    return _finish(*_scene(level, title or _title(level)), path)


def render_rollout(
    level: Level, cells: Sequence[int] | np.ndarray, path: str | Path | None = None, title: str | None = None
) -> Image.Image:
    """Picture of a trajectory: visit heat per cell plus the path through visited cells.

    cells: the agent's cell at each step, in order ([T] ints, the start included or not).
    The line breaks wherever consecutive cells are not neighbours: an episode reset.
    The last position is a dot.
    """
    cells = np.asarray(cells, np.int64).reshape(-1)
    counts = np.bincount(cells, minlength=MAX_SIZE * MAX_SIZE).astype(np.float64)
    heat = np.log1p(counts) / np.log1p(counts.max()) if counts.max() > 0 else counts
    rows, cols = np.divmod(cells, MAX_SIZE)
    jumps = np.flatnonzero(np.abs(np.diff(rows)) + np.abs(np.diff(cols)) > 1) + 1
    paths = [[_centre(c) for c in seg] for seg in np.split(cells, jumps) if len(seg)]
    size, shapes = _scene(level, title or _title(level, f", {len(cells)} steps"), heat, paths)
    if len(cells):
        x, y = _centre(cells[-1])
        shapes.append(("ellipse", (x - 6, y - 6, x + 6, y + 6), _PATH, _TEXT, 1))
    return _finish(size, shapes, path)
