"""Every config key of a job and its type, read from a file, so that a job's layers are
checked for unknown keys and mistyped values without importing the core (JAX): `groove
train -o nosuchkey=1` is refused in the time Python takes to start.

``schema.json`` is written from the dataclasses (`TrainJobConfig` and the core's configs
inside it) by ``python -m services.config.schema``, and a test fails when it differs from
them, so it cannot drift. The full validation (ranges, choices, the core's own checks)
still runs once the dataclasses are built (`services.config.job.validate`).

Types are written as Python spells them (``int``, ``float | None``, ``tuple[int, int]``),
and read back by a parser of that small vocabulary only.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from importlib import resources

from services.config import typed as typed_config
from services.runtime.errors import UsageError

SCHEMA_FILE = "schema.json"
CHOICES_FILE = "choices.json"  # dotted key -> the values it may take (`job.choices`)
_VOCABULARY = {"int": int, "float": float, "bool": bool, "str": str, "None": type(None)}


def schema_of(cls) -> dict:
    """``{key: type text, section: {...}}`` of the dataclass ``cls``, nested as the config is."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints[f.name]
        out[f.name] = schema_of(tp) if dataclasses.is_dataclass(tp) else _spell(tp)
    return out


def _spell(tp) -> str:
    text = getattr(tp, "__name__", None) if isinstance(tp, type) else None
    text = text or str(tp).replace("typing.", "")
    if _parse(text) != tp:
        raise TypeError(f"config field type {tp!r} is outside the schema's vocabulary")
    return text


def _parse(text: str):
    """The type a schema entry spells: a name of the vocabulary, ``A | B``, ``tuple[A, B]``."""
    if " | " in text:
        return typing.Union[tuple(_parse(part) for part in text.split(" | "))]
    if text.startswith("tuple[") and text.endswith("]"):
        return tuple[tuple(... if x == "..." else _parse(x) for x in text[6:-1].split(", "))]
    if text not in _VOCABULARY:
        raise TypeError(f"config schema: unknown type {text!r}")
    return _VOCABULARY[text]


def load() -> dict:
    return json.loads(resources.files("services").joinpath("config", SCHEMA_FILE).read_text())


def load_choices() -> dict[str, list]:
    return json.loads(resources.files("services").joinpath("config", CHOICES_FILE).read_text())


def check_choices(data: dict) -> None:
    """A UsageError, with the nearest value, for a key of ``data`` set outside its list."""
    for key, allowed in load_choices().items():
        node = data
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            typed_config.choice(node, allowed, key)


def check(data: dict, schema: dict | None = None, prefix: str = "") -> None:
    """A UsageError naming the first unknown key or mistyped value of ``data`` (a job's
    merged layers), as building the dataclasses would raise it; nothing when all is well."""
    top = schema is None
    schema = load() if schema is None else schema
    typed_config.refuse_unknown(data, schema, prefix)
    for name, value in data.items():
        key, want = prefix + name, schema[name]
        if isinstance(want, dict):
            if not isinstance(value, dict):
                raise UsageError(f"config key {key!r} must be a mapping")
            check(value, want, key + ".")
        else:
            typed_config.coerce(value, _parse(want), key)
    if top:
        check_choices(data)


def main() -> None:
    """Write ``schema.json`` from the dataclasses (imports the core)."""
    # Imported here: the check above must stay free of JAX, which job.py imports.
    from services.config.job import TrainJobConfig

    from services.config.job import choices

    path = resources.files("services").joinpath("config", SCHEMA_FILE)
    path.write_text(json.dumps(schema_of(TrainJobConfig), indent=1) + "\n")
    print(f"wrote {path}")
    path = resources.files("services").joinpath("config", CHOICES_FILE)
    path.write_text(json.dumps({k: list(v) for k, v in choices().items()}, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
