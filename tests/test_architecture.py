"""The layering as import contracts (pyproject [tool.importlinter]), checked on every CI run."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# modules allowed to import evaluation (it sits above what it evaluates) or to be the top
ABOVE = {"evaluation", "service", "client"}


def _contracts() -> dict[str, dict]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return {c["id"]: c for c in cfg["contracts"]}


def test_import_contracts_are_kept() -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    res = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "BROKEN" not in res.stdout and "KEPT" in res.stdout


def test_every_library_module_is_under_the_evaluation_contract() -> None:
    """A new top-level module must be listed (so nothing slips past the contract)."""
    top = {p.stem if p.is_file() else p.name for p in (ROOT / "charsim").iterdir()
           if (p.suffix == ".py" and p.stem not in ("__init__", "__main__"))
           or (p.is_dir() and (p / "__init__.py").is_file())}
    listed = {m.removeprefix("charsim.") for m in _contracts()["top"]["source_modules"]}
    assert top - ABOVE == listed


def test_no_library_module_imports_the_cli() -> None:
    """charsim.cli is mapped from cli/ and invisible to the import graph: read the sources."""
    offenders = []
    for path in (ROOT / "charsim").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n == "charsim.cli" or n.startswith("charsim.cli.") for n in names):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    allowed = {"charsim/__main__.py"}  # `python -m charsim` runs the CLI
    assert [o for o in offenders if o.split(":")[0] not in allowed] == []
