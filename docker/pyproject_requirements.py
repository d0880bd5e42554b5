"""Print pyproject.toml's pinned dependencies as a requirements file, for the image builds.

The images install the project's own pins and nothing else, so they cannot drift from
pyproject.toml. The CUDA image installs what `pip install '.[cuda]'` does: the `cuda`
optional dependencies replace the base pin of the same name (`jax[cpu]==V` becomes
`jax[cuda12]==V`, same V) and add the rest (`nvidia-ml-py`). Standard library only: it
runs before anything is installed.

    python docker/pyproject_requirements.py pyproject.toml                    # as pinned
    python docker/pyproject_requirements.py pyproject.toml --extra cuda       # GPU image
    python docker/pyproject_requirements.py pyproject.toml --jax-extra cuda12 # just swap jax's extra
    python docker/pyproject_requirements.py pyproject.toml --only mlflow      # one pin
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib

# `jax[cpu]==0.10.2`: the extra and an exact pin. Anything looser would let the CUDA
# image resolve a different jax than the CPU one, so it is refused rather than swapped.
_JAX_PIN = re.compile(r"^jax\[(?P<extra>[A-Za-z0-9_.-]+)\]==(?P<version>[A-Za-z0-9_.+!-]+)$")
_NAME = re.compile(r"^[A-Za-z0-9_.-]+")


def dependencies(pyproject_path: str) -> list[str]:
    with open(pyproject_path, "rb") as f:
        return list(tomllib.load(f)["project"]["dependencies"])


def requirement_name(requirement: str) -> str:
    """`ray[default]==2.60.0` -> `ray` (lower case, `_` read as `-`, as pip compares names)."""
    match = _NAME.match(requirement.strip())
    if match is None:
        raise ValueError(f"not a requirement: {requirement!r}")
    return match.group(0).lower().replace("_", "-")


def jax_pin(deps: list[str]) -> tuple[str, str]:
    """The (extra, version) of the one exact `jax[...]==` pin; ValueError otherwise."""
    pins = [m for m in (_JAX_PIN.match(d.replace(" ", "")) for d in deps) if m]
    jax_lines = [d for d in deps if requirement_name(d) == "jax"]
    if len(pins) != 1 or len(jax_lines) != 1:
        raise ValueError(f"expected exactly one `jax[EXTRA]==VERSION` requirement, found {jax_lines}")
    return pins[0]["extra"], pins[0]["version"]


def optional(pyproject_path: str, extra: str) -> list[str]:
    with open(pyproject_path, "rb") as f:
        extras = tomllib.load(f)["project"].get("optional-dependencies", {})
    if extra not in extras:
        raise ValueError(f"no optional dependencies {extra!r} in {pyproject_path}")
    return list(extras[extra])


def requirements(pyproject_path: str, jax_extra: str | None = None, only: list[str] | None = None,
                 extra: str | None = None) -> list[str]:
    deps = dependencies(pyproject_path)
    if extra is not None:
        jax_pin(deps)  # the base must pin jax exactly, or the swap below could drift
        added = optional(pyproject_path, extra)
        by_name = {requirement_name(a): a for a in added}
        if "jax" in by_name and jax_pin([by_name["jax"]])[1] != jax_pin(deps)[1]:
            raise ValueError(f"extra {extra!r} pins another jax version than the base: {by_name['jax']}")
        deps = [by_name.pop(requirement_name(d), d) for d in deps] + list(by_name.values())
    if jax_extra is not None:
        _, version = jax_pin(deps)
        deps = [f"jax[{jax_extra}]=={version}" if requirement_name(d) == "jax" else d for d in deps]
    if only:
        wanted = {requirement_name(n) for n in only}
        deps = [d for d in deps if requirement_name(d) in wanted]
        missing = wanted - {requirement_name(d) for d in deps}
        if missing:
            raise ValueError(f"not pinned in {pyproject_path}: {sorted(missing)}")
    return deps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pyproject")
    parser.add_argument("--extra", help="add an optional-dependency group, its pins replacing the base's of the same name")
    parser.add_argument("--jax-extra", help="replace the jax extra, keeping its pinned version")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="print only these pins")
    args = parser.parse_args(argv)
    try:
        lines = requirements(args.pyproject, args.jax_extra, args.only, args.extra)
    except (OSError, KeyError, ValueError) as e:
        # A docker build must stop here, not go on to install an unpinned set.
        print(f"pyproject_requirements: {e}", file=sys.stderr)
        return 1
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
