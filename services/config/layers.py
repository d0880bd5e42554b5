"""The layers of a job's config as plain nested dicts, before any type is built: the
preset, ``--config FILE``, ``-o key=value`` overrides and the dedicated flags, each merged
over the one before (the order is `services.config.job`'s docstring).

JAX-free, like `services.config.schema`, so that `groove train` refuses a mistyped key or
value before it imports the core (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from services.config import typed as typed_config
from services.config.presets import DEFAULT_PRESET, PRESETS
from services.runtime.errors import UsageError


def preset_dict(name: str) -> dict:
    """The raw dict of a preset file in ``services/config/presets/``."""
    if name not in PRESETS:
        raise UsageError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    text = resources.files("services").joinpath("config", "presets", f"{name}.yaml").read_text()
    return _mapping(yaml.safe_load(text), f"preset {name}")


def file_dict(path: str | Path) -> dict:
    """The raw dict of a ``--config FILE``."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise UsageError(f"--config {path}: no such file") from None
    except OSError as e:
        raise UsageError(f"--config {path}: {e.strerror or e}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise UsageError(f"--config {path}: not valid YAML{where}") from None
    return _mapping(data, f"--config {path}")


def _mapping(data: Any, what: str) -> dict:
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UsageError(f"{what}: expected a mapping of config keys at the top level")
    return data


def job_data(
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: list[str] = (),
    flags: dict[str, Any] | None = None,
) -> dict:
    """The job's layers merged into one nested dict (flags that are None left out)."""
    data = preset_dict(preset or DEFAULT_PRESET)
    if config_file is not None:
        data = typed_config.merge(data, file_dict(config_file))
    for o in overrides:
        typed_config.apply_override(data, o)
    for key, value in (flags or {}).items():
        if value is not None:
            data[key] = value
    return data
