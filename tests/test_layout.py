"""The import rules that keep the layers apart (docs/architecture.md):

- `groove_core` imports nothing from `services`, nor Ray, MLflow or orbax;
- no command module (`services/cli/*.py`) imports another; what they share is in
  `services/cli/common.py`, and only the dispatcher `services/cli/__init__.py` imports them;
- `services.training` and `services.metatest` never import `services.cli`;
- no module of `services` imports the CLI at all, except the CLI itself;
- the modules of `services` import one another without a cycle.
Module sizes are the house structure check's (`shared/tools`).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ROOT / "services"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (top level or inside functions); ``from a import b``
    counts as importing both ``a`` and ``a.b``."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def service_modules() -> dict[str, Path]:
    return {module_name(p): p for p in SERVICES.rglob("*.py")}


def test_core_imports_no_service_and_no_distributed_stack():
    for path in (ROOT / "groove_core").rglob("*.py"):
        bad = {m for m in imports(path) if m.split(".")[0] in ("services", "ray", "mlflow", "orbax")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def _is_command(module: str) -> bool:
    """``services.cli.train`` or a name in it; ``services.cli.common`` and its names are shared."""
    parts = module.split(".")
    return len(parts) >= 3 and parts[:2] == ["services", "cli"] and parts[2] != "common"


def test_no_command_module_imports_another():
    commands = [p for p in (SERVICES / "cli").glob("*.py") if p.stem not in ("__init__", "__main__", "common")]
    assert len(commands) >= 8, "the command modules moved: update this test"
    for path in commands:
        me = module_name(path)
        bad = {m for m in imports(path) if _is_command(m) and not (m == me or m.startswith(me + "."))}
        assert not bad, f"{path.relative_to(ROOT)} imports command modules {sorted(bad)}"


def test_nothing_outside_the_cli_imports_it():
    for name, path in service_modules().items():
        if name == "services.cli" or name.startswith("services.cli."):
            continue
        bad = {m for m in imports(path) if m == "services.cli" or m.startswith("services.cli.")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def _service_graph() -> dict[str, set[str]]:
    """Module → the `services` modules it imports, names resolved to modules that exist
    (``from services.runtime import paths`` is an edge to ``services.runtime.paths``)."""
    modules = service_modules()
    graph = {}
    for name, path in modules.items():
        targets = {m for m in imports(path) if m in modules and m != name}
        # `from pkg import mod` also names pkg; keep the package edge only when no module of it is meant.
        graph[name] = {t for t in targets if not any(o.startswith(t + ".") for o in targets)}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a list of modules, or None (depth-first, colouring)."""
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if colour.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in colour and (found := visit(nxt)):
                return found
        stack.pop()
        colour[node] = 2
        return None

    for node in sorted(graph):
        if node not in colour and (found := visit(node)):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_services_has_no_import_cycle():
    graph = _service_graph()
    assert "services.training.coordinator" in graph  # the walk found the subpackages
    assert find_cycle(graph) is None, " → ".join(find_cycle(graph))
