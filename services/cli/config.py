"""`groove config show`: every config key with its type, its default and the value a run
would get.

    groove config show [--preset P] [--config FILE] [-o KEY=VALUE ...] [--json]

The value is what `groove train` with the same ``--preset``/``--config``/``-o`` would
run (validated the same way: a bad key is the same one-line error); the default is the
code's own, before any preset. A ``*`` marks the keys whose value differs from it.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import json

from services.config import typed as typed_config
from services.config.presets import PRESETS


def add_parser(sub) -> None:
    p = sub.add_parser("config", help="show the configuration keys, their types, defaults and values",
                       description="Inspect groove's configuration.")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="show")
    show = verbs.add_parser("show", help="every key with its type, default and resolved value",
                            description="Every config key with its type, the code's default, and the value "
                            "`groove train` would run with the same --preset, --config and -o.")
    show.add_argument("--preset", choices=PRESETS, default=None, help="base configuration (default: cpu)")
    show.add_argument("--config", metavar="FILE", default=None, help="YAML file of config keys over the preset")
    show.add_argument("-o", "--override", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                      help="set one config key (dotted, value as YAML); repeatable")
    show.add_argument("--json", action="store_true", help="one JSON object per key instead of a table")
    show.set_defaults(run=run)


def _text(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_text(x) for x in v) + "]"
    return str(v)


def run(args) -> int:
    from services.config import job as config

    job = config.resolve(args.preset, args.config, args.overrides, {})
    rows = typed_config.describe(config.TrainJobConfig, config.TrainJobConfig(), job)
    if args.json:
        for key, tp, default, value in rows:
            print(json.dumps({"key": key, "type": tp, "default": typed_config.to_dict_value(default),
                              "value": typed_config.to_dict_value(value)}))
        return 0
    widths = [max(len(r[0]) for r in rows), max(len(r[1]) for r in rows), max(len(_text(r[2])) for r in rows)]
    print(f"  {'key':<{widths[0]}}  {'type':<{widths[1]}}  {'default':<{widths[2]}}  value"
          "    (* the value differs from the code's default: a preset, --config or -o set it)")
    for key, tp, default, value in rows:
        mark = "*" if value != default else " "
        print(f"{mark} {key:<{widths[0]}}  {tp:<{widths[1]}}  {_text(default):<{widths[2]}}  {_text(value)}")
    return 0
