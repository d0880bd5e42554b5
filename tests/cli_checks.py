"""Shared checks for tests that drive the `groove` CLI, in-process or as the installed
console script."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from services.cli import main


def run_cli(capsys, *argv):
    """``(exit code, stdout, stderr)`` of ``groove *argv`` run in this process."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_json_line(out: str) -> dict:
    lines = out.strip().splitlines()
    assert len(lines) == 1, out
    return json.loads(lines[0])


def one_line_error(err: str) -> str:
    """The single ``groove: error: ...`` line of ``err``; fails on anything more."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("groove: error: "), err
    assert "Traceback" not in err
    return lines[0]


def set_groove_home(path):
    """Point GROOVE_HOME at ``path``; returns a function that restores the old value."""
    old = os.environ.get("GROOVE_HOME")
    os.environ["GROOVE_HOME"] = str(path)

    def restore():
        if old is None:
            os.environ.pop("GROOVE_HOME", None)
        else:
            os.environ["GROOVE_HOME"] = old

    return restore


def signal_console_train(args, ready, sig, env=None, timeout: float = 300):
    """Run the installed ``groove train *args`` until ``ready()`` (polled while it runs;
    at most 600 s), then send it ``sig``. ``(returncode, stdout, stderr)``; fails if it
    ended before it was ready."""
    import jax

    exe = shutil.which("groove") or str(Path(sys.executable).parent / "groove")
    env = {
        **os.environ,
        "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or "",
        "PYTHONUNBUFFERED": "1",
        **(env or {}),
    }
    proc = subprocess.Popen([exe, "train", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None and not ready():
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out, err
