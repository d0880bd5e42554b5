"""The `groove` command line. Subcommands live in modules of their own; each registers
its parser with ``add_parser(subparsers)`` and runs through ``args.run(args)``.

Every error a user can cause ends here as one line on stderr and a non-zero exit code
(2 for usage and configuration, 1 for runtime failures), never a traceback.

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import argparse
import difflib
import os
import re
import sys

from services.cli import baseline as cli_baseline
from services.cli import campaign as cli_campaign
from services.cli import compare as cli_compare
from services.cli import config as cli_config
from services.cli import levels as cli_levels
from services.cli import metatest as cli_metatest
from services.cli import sync as cli_sync
from services.cli import train as cli_train
from services.cli import ui as cli_ui
from services.runtime.errors import RuntimeFailure, UsageError


class _Parser(argparse.ArgumentParser):
    def parse_args(self, args=None, namespace=None):
        """argparse's, with the nearest option named for an unrecognised one (``--resmue``:
        did you mean '--resume'?), from the options of the command given."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            flag = next((e.split("=")[0] for e in extras if e.startswith("-")), "")
            near = difflib.get_close_matches(flag, _options(self, ns), n=1, cutoff=0.6) if flag else []
            self.error(f"unrecognized arguments: {' '.join(extras)}" + (f"; did you mean {near[0]!r}?" if near else ""))
        return ns

    def error(self, message):  # argparse's own errors: one line, exit 2
        # `main` says "groove: error:" already; a subcommand's parser names the command.
        where = self.prog.removeprefix("groove").strip()
        raise UsageError(f"{where}: {_suggest(message)}" if where else _suggest(message))


def _options(parser: argparse.ArgumentParser, ns) -> list[str]:
    """The option strings of ``parser`` and of the subcommands ``ns`` chose, nested."""
    out = []
    for action in parser._actions:
        out += [o for o in action.option_strings if o.startswith("--")]
        if isinstance(action, argparse._SubParsersAction):
            chosen = action.choices.get(getattr(ns, action.dest, None) or "")
            if chosen is not None:
                out += _options(chosen, ns)
    return out


def _suggest(message: str) -> str:
    """argparse's "invalid choice: 'trian' (choose from ...)" with the nearest choice named."""
    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if not m:
        return message
    choices = re.findall(r"'([^']*)'", m.group(2)) or [c.strip() for c in m.group(2).split(",")]
    near = difflib.get_close_matches(m.group(1), choices, n=1, cutoff=0.6)
    return f"{message}; did you mean {near[0]!r}?" if near else message


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="groove", description="GROOVE: meta-learned RL update rules.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    cli_levels.add_parser(sub)
    cli_baseline.add_parser(sub)
    cli_train.add_parser(sub)
    cli_metatest.add_parser(sub)
    cli_metatest.add_export_parser(sub)
    cli_compare.add_parser(sub)
    cli_campaign.add_parser(sub)
    cli_sync.add_parser(sub)
    cli_config.add_parser(sub)
    cli_ui.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    try:
        args = build_parser().parse_args(argv)
        return int(args.run(args) or 0)
    except (UsageError, RuntimeFailure) as e:
        print(f"groove: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("groove: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`groove config show | head`): nothing left to say. Point
        # stdout at /dev/null so the interpreter's final flush does not fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
