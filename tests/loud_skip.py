"""The loud skip of a test that needs what this machine refuses (root, mounts, namespaces)."""

from __future__ import annotations

import sys
import warnings

import pytest


def skip_loudly(what: str, why: str | None) -> None:
    """Skip, with a line on stderr and a warning, when ``why`` says these tests cannot run here."""
    if why:
        msg = f"{what} NOT RUN: {why}"
        print(f"\n*** {msg} ***", file=sys.stderr)
        warnings.warn(msg)
        pytest.skip(msg)
