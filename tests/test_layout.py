"""The import rules that keep the two layers apart (docs/architecture.md):

- `groove_core` imports nothing from `services`, nor Ray, MLflow or orbax;
- no command module (`services/cli_*.py`) imports another; what they share is in
  `services/cli_common.py`, and only the dispatcher `services/cli.py` imports them all;
- no non-command module of `services` imports a command module.
Import cycles and module sizes are the house structure check's (`shared/tools`).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (top level or inside functions)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_core_imports_no_service_and_no_distributed_stack():
    for path in (ROOT / "groove_core").rglob("*.py"):
        bad = {m for m in imports(path) if m.split(".")[0] in ("services", "ray", "mlflow", "orbax")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def _is_command(module: str) -> bool:
    name = module.split(".")[-1]
    return module.startswith("services.") and name.startswith("cli_") and name != "cli_common"


def test_no_command_module_imports_another():
    for path in (ROOT / "services").glob("*.py"):
        me = f"services.{path.stem}"
        if path.stem == "cli":
            continue
        bad = {m for m in imports(path) if _is_command(m) and m != me}
        assert not bad, f"{path.relative_to(ROOT)} imports command modules {sorted(bad)}"
