"""`groove levels`: look at Grid-World levels.

    groove levels show NAME --png FILE [--seed S]   draw a level as PNG (and SVG beside it)
    groove levels show NAME --json FILE [--seed S]  write the level's layout as JSON
    groove levels optimal NAME [--seed S]           its exact optimal return, one JSON line

NAME is a handcrafted level (dense, sparse, long, longer, long_dense), ``random`` or
``random:SEED``, or a level of the meta-test's Grid-World sets (``maze_g1_007``,
``maze7_g1_007``, ``openmaze_g1_007``, ``maze150_g1_007``, ``heldout_012``: the levels
`groove metatest --envs` scores). For a handcrafted level the seed places its start and
objects; for ``random`` it draws the level; a meta-test level is fixed by its name. Each
command prints one JSON line naming the level and the seed that made it (null for a
meta-test level), so its output can be joined with other runs'.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import json

from services.cli.common import resolve_level
from services.runtime.errors import RuntimeFailure, UsageError, check_writable


def add_parser(sub) -> None:
    p = sub.add_parser("levels", help="show Grid-World levels and their optimal returns",
                       description="Look at Grid-World levels: draw one, write its layout, or compute its "
                       "exact optimal return by dynamic programming.")
    levels = p.add_subparsers(dest="levels_command", required=True, parser_class=type(p))

    show = levels.add_parser("show", help="draw a level as a PNG picture and/or write it as JSON",
                             description="Draw a level (walls, start, objects) as a PNG and/or write its layout as JSON.")
    _level_args(show)
    show.add_argument("--png", metavar="FILE", help="where to write the picture")
    show.add_argument("--json", metavar="FILE", help="where to write the layout as JSON")
    show.set_defaults(run=run_show)

    opt = levels.add_parser("optimal", help="exact optimal expected return (dynamic programming)",
                            description="The exact optimal expected return of a level, by dynamic programming "
                            "over its states (one JSON line).")
    _level_args(opt)
    opt.set_defaults(run=run_optimal)


def _level_args(p) -> None:
    p.add_argument("name", metavar="NAME", help="dense|sparse|long|longer|long_dense|random|random:SEED, or a "
                   "meta-test level (maze_g1_007, heldout_012)")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="layout seed of a handcrafted level, or the draw of `random` (default 0)",
    )


def level_json(level) -> dict:
    """A level's layout as plain JSON: ``height``, ``width``, ``walls`` (rows of 0/1),
    ``start`` [r, c], ``max_steps``, ``lifetime`` and ``objects`` [{``cell`` [r, c],
    ``reward``, ``p_terminate``, ``p_respawn``}]."""
    import numpy as np

    from groove_core.envs.gridworld import MAX_SIZE

    lv = {k: np.asarray(v) for k, v in vars(level).items()}
    h, w = int(lv["height"]), int(lv["width"])
    rc = lambda cell: list(divmod(int(cell), MAX_SIZE))  # noqa: E731
    return {
        "height": h,
        "width": w,
        "walls": lv["walls"].reshape(MAX_SIZE, MAX_SIZE)[:h, :w].astype(int).tolist(),
        "start": rc(lv["start"]),
        "max_steps": int(lv["max_steps"]),
        "lifetime": int(lv["lifetime"]),
        "objects": [
            {"cell": rc(lv["obj_cell"][i]), "reward": float(lv["obj_reward"][i]),
             "p_terminate": float(lv["obj_p_terminate"][i]), "p_respawn": float(lv["obj_p_respawn"][i])}
            for i in np.flatnonzero(lv["obj_valid"])
        ],
    }


def run_show(args) -> int:
    if not args.png and not args.json:
        raise UsageError("levels show: give --png FILE, --json FILE, or both")
    png = check_writable("--png", args.png) if args.png else None
    out = check_writable("--json", args.json) if args.json else None
    level, seed = resolve_level(args.name, args.seed)
    line = {"level": args.name, "seed": seed}
    try:
        if png is not None:
            from groove_core.envs.render import render_level

            title = (
                f"{args.name}{'' if seed is None else f', seed {seed}'}: {int(level.height)}x{int(level.width)}, "
                f"{int(level.obj_valid.sum())} objects, max_steps {int(level.max_steps)}"
            )
            render_level(level, png, title=title)
            line["png"], line["svg"] = str(png), str(png.with_suffix(".svg"))
        if out is not None:
            out.write_text(json.dumps({"level": args.name, "seed": seed, **level_json(level)}, indent=1) + "\n")
            line["json"] = str(out)
    except OSError as e:
        raise RuntimeFailure(f"could not write {e.filename or 'the output'}: {e.strerror or e}") from None
    print(json.dumps(line))
    return 0


def run_optimal(args) -> int:
    level, seed = resolve_level(args.name, args.seed)
    import jax

    from groove_core.envs.optimal import optimal_return

    value = float(jax.jit(optimal_return)(level))
    print(json.dumps({"level": args.name, "seed": seed, "optimal_return": value}))
    return 0
