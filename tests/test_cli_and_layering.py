"""The console script's dispatcher and the dependency rule between packages."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from selfsup3d.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_unknown_command_exits_2(capsys):
    assert main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err


def test_every_command_module_exists():
    for name, (module, _) in COMMANDS.items():
        path = ROOT / (module.replace(".", "/") + ".py")
        assert path.exists(), f"{name}: {path} missing"


def _top(module: str) -> str:
    return "service.client" if module == "service.client" else module.split(".")[0]


def _imports(package: str) -> set[str]:
    """Top-level names a package imports (``service.client`` counts as its own name)."""
    found = set()
    paths = [ROOT / package] if package.endswith(".py") else (ROOT / package).rglob("*.py")
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found |= {_top(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(_top(node.module))
    return found


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("mapping", {"service", "trainer", "torch", "fastapi", "onnxruntime"}),
        ("service", {"torch", "trainer"}),
        # The trainer talks to the service only through its HTTP client.
        ("trainer", {"fastapi", "service", "uvicorn"}),
        ("service/client.py", {"fastapi", "torch", "uvicorn", "service", "onnxruntime"}),
    ],
)
def test_dependency_rule(package, forbidden):
    assert not (_imports(package) & forbidden)


def test_mapping_imports_without_torch():
    """mapping works where torch is not installed (import with torch blocked)."""
    code = (
        "import sys, importlib, pkgutil\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'fastapi'):\n"
        "            raise ImportError('blocked: ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import mapping\n"
        "for m in pkgutil.iter_modules(mapping.__path__):\n"
        "    importlib.import_module('mapping.' + m.name)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
