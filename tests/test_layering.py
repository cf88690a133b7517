"""The layering rule: the core (``twin/``) never imports the adapters or the CLI, and the
libraries of the outside world (pymavlink, mcap) are imported only in ``adapters/``."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the package's entry point (``python -m twin``) is the one core module that starts the CLI
ENTRY_POINT = ROOT / "twin" / "__main__.py"


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import statement in ``path``, nested ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.append((node.lineno, node.module))
    return out


def _offences(folder: str, banned: tuple[str, ...]) -> list[str]:
    found = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        if path == ENTRY_POINT:
            continue
        for line, module in _imports(path):
            if any(module == b or module.startswith(b + ".") for b in banned):
                found.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return found


def test_the_core_imports_neither_adapters_nor_cli_nor_the_io_libraries():
    banned = ("twin.adapters", "twin.cli", "adapters", "cli", "pymavlink", "mcap")
    assert _offences("twin", banned) == []


def test_only_adapters_import_pymavlink_and_mcap():
    for folder in ("cli", "datasets"):
        assert _offences(folder, ("pymavlink", "mcap")) == []


def test_the_check_finds_an_offence(tmp_path, monkeypatch):
    (tmp_path / "twin").mkdir()
    (tmp_path / "twin" / "bad.py").write_text("def f():\n    from twin.adapters import x\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _offences("twin", ("twin.adapters",)) == ["twin/bad.py:2 imports twin.adapters"]
