"""The command line as a user meets it: help that imports nothing heavy, `groove config
show`, "did you mean" for a mistyped key, and usage lines that say what is required."""

from __future__ import annotations

import json
import subprocess
import sys

from services.config import job as config

from cli_checks import one_line_error, run_cli


def test_help_imports_neither_jax_nor_ray_nor_mlflow():
    """What keeps `groove --help` under a second (benchmarks/cli_latency.py measures it)."""
    code = ("import sys, contextlib, io\n"
            "from services import cli\n"
            "p = cli.build_parser()\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    for argv in ([], ['train'], ['metatest'], ['config', 'show'], ['sync'], ['ui']):\n"
            "        try:\n"
            "            p.parse_args([*argv, '--help'])\n"
            "        except SystemExit:\n"
            "            pass\n"
            "print(sorted(m for m in ('jax', 'ray', 'mlflow', 'flax', 'optax') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_python_m_services_cli_is_the_groove_command():
    """How the experiments run a training tree's own code (no install): its exit code and
    one-line errors are the command's."""
    r = subprocess.run([sys.executable, "-m", "services.cli", "train", "--preset", "nowhere"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "invalid choice: 'nowhere'" in r.stderr and "Traceback" not in r.stderr


def test_every_subcommand_has_a_description(capsys):
    from services.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0]
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert set(helps) == set(sub.choices) and all(helps.values()), helps
    for name, parser in sub.choices.items():
        assert parser.description, name


def test_metatest_usage_shows_the_eta_source_as_required():
    from services.cli import build_parser

    metatest = build_parser()._subparsers._group_actions[0].choices["metatest"]
    assert "(--checkpoint DIR | --run-id ID | --eta FILE | --model URI | --untrained)" in " ".join(metatest.format_usage().split())
    assert "{'gridworld'" not in metatest.format_help()  # defaults read as values, not a dict


def test_config_show_lists_every_key_with_type_default_and_value(capsys):
    code, out, _ = run_cli(capsys, "config", "show", "--preset", "smoke", "-o", "seed=7")
    assert code == 0
    lines = out.splitlines()
    rows = {line[2:].split()[0]: line for line in lines[1:]}
    flat = config.typed_config.flatten(config.to_dict(config.resolve("smoke")))
    assert set(rows) == set(flat)  # every key, nothing else
    assert rows["seed"].startswith("*") and rows["seed"].split()[-1] == "7"
    assert rows["num_lifetimes"].split()[1:] == ["num_lifetimes", "int", "512", "4"]
    assert rows["tracking_wait_s"].startswith(" ")  # unchanged from the default: no mark
    assert "(* the value differs from the code's default" in lines[0]  # the mark is explained
    assert rows["levels.max_steps_range"].split("  ")[-1].strip() == "[10, 50]"

    code, out, _ = run_cli(capsys, "config", "show", "--json")
    parsed = [json.loads(line) for line in out.splitlines()]
    assert {"key": "meta.num_envs", "type": "int", "default": 64, "value": config.resolve().meta.num_envs} in parsed


def test_a_mistyped_key_gets_did_you_mean(capsys):
    code, _, err = run_cli(capsys, "config", "show", "-o", "curriculum.scor=uniform")
    assert code == 2
    assert "unknown config key 'curriculum.scor'; did you mean 'curriculum.score'?" in one_line_error(err)
    code, _, err = run_cli(capsys, "config", "show", "-o", "zzzz=1")
    assert code == 2 and one_line_error(err).endswith("unknown config key 'zzzz'")


def test_compare_names_a_missing_file_first(capsys, tmp_path):
    code, _, err = run_cli(capsys, "compare", str(tmp_path / "nope.json"))
    assert code == 2 and "nope.json: no such file" in one_line_error(err)


def test_a_mistyped_command_gets_one_line_with_a_suggestion(capsys):
    code, _, err = run_cli(capsys, "trian")
    line = one_line_error(err)
    assert code == 2 and line.count("groove") == 1  # not "groove: error: groove: ..."
    assert line.endswith("did you mean 'train'?")
    code, _, err = run_cli(capsys, "metatest", "--suite", "minatr")
    line = one_line_error(err)
    assert line.startswith("groove: error: metatest: argument --suite") and line.endswith("did you mean 'minatar'?")
    code, _, err = run_cli(capsys, "zzzz")  # nothing near: no guess
    assert "did you mean" not in one_line_error(err)
    code, _, err = run_cli(capsys, "train", "--resmue", "x")  # an option, from the command's own
    assert code == 2 and one_line_error(err).endswith("unrecognized arguments: --resmue x; did you mean '--resume'?")
    code, _, err = run_cli(capsys, "campaign", "run", "c", "--adress", "u")  # a verb's, nested
    assert one_line_error(err).endswith("did you mean '--address'?")


def test_a_mistyped_config_key_is_refused_before_jax_is_imported():
    """`groove train -o nosuchkey=1`: exit 2, one line with the suggestion, and JAX never
    imported (its import is most of the seconds such a refusal used to take)."""
    probe = ("import sys; from services.cli import main; code = main(['train', '-o', 'curriculum.replay_prbo=1']); "
             "print('jax' in sys.modules, code)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["False", "2"], out.stdout + out.stderr
    assert out.stderr.strip() == ("groove: error: unknown config key 'curriculum.replay_prbo'; "
                                  "did you mean 'curriculum.replay_prob'?")


def test_ctrl_c_and_sigterm_stop_the_unit_of_work_then_a_second_one_aborts(capsys):
    """The commands' stop handler, in this process: the first SIGINT (Ctrl-C) or SIGTERM
    (`ray job stop`) sets the stop and says so; a second one aborts (KeyboardInterrupt);
    restoring puts the previous handlers back. (`groove train` under Ctrl-C end to end:
    `test_console_script_stops_cleanly_on_sigint`, under `slow`.)"""
    import os
    import signal
    import threading
    import time

    import pytest

    from services.cli.common import install_stop_signals

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for first, second in ((signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGINT)):
        stop = threading.Event()
        restore = install_stop_signals(stop, "stopping after this step")
        try:
            os.kill(os.getpid(), first)
            assert stop.wait(5) and "stopping after this step" in capsys.readouterr().err
            with pytest.raises(KeyboardInterrupt):  # the handler runs as the kill returns
                os.kill(os.getpid(), second)
                time.sleep(1)
        finally:
            restore()
    assert {s: signal.getsignal(s) for s in before} == before
