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
        "for m in pkgutil.walk_packages(mapping.__path__, 'mapping.'):\n"
        "    importlib.import_module(m.name)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_the_shared_command_module_needs_only_the_standard_library():
    """mapping, service and trainer all import selfsup3d.command: it may import none of them."""
    assert _imports("selfsup3d/command.py") <= set(sys.stdlib_module_names) | {"__future__"}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_exits_2_on_domain_errors_through_the_shared_wrapper(name):
    import importlib

    module = importlib.import_module(COMMANDS[name][0])
    wrapped = getattr(module.main, "__wrapped__", None)
    assert wrapped is not None, f"{name}: main is not wrapped by selfsup3d.command.command"
    source = Path(module.__file__).read_text(encoding="utf-8")
    assert "return 2" not in source, f"{name}: its own copy of the error exit"
    assert "argparse.ArgumentParser(" not in source, f"{name}: use selfsup3d.command.ArgumentParser"


def test_wrapper_turns_domain_errors_into_one_line(capsys):
    from selfsup3d.command import CommandError, command

    @command("selfsup3d x", errors={FloatingPointError: 1})
    def main(argv):
        kind = argv[0]
        if kind == "value":
            raise ValueError("a.txt:3: bad\nsecond line")
        if kind == "missing":
            raise FileNotFoundError(2, "No such file or directory", "b.txt")
        if kind == "own":
            raise CommandError("nope", code=3)
        if kind == "nan":
            raise FloatingPointError("loss is nan")
        raise KeyError(kind)  # a bug: not caught

    for argv, code, text in (
        (["value"], 2, "selfsup3d x: a.txt:3: bad second line"),
        (["missing"], 2, "selfsup3d x: b.txt: No such file or directory"),
        (["own"], 3, "selfsup3d x: nope"),
        (["nan"], 1, "selfsup3d x: loss is nan"),
    ):
        assert main(argv) == code
        assert capsys.readouterr().err == text + "\n"
    with pytest.raises(KeyError):
        main(["bug"])


def test_unknown_flag_is_named_before_missing_required_ones(capsys):
    from selfsup3d.command import ArgumentParser

    p = ArgumentParser(prog="selfsup3d t")
    p.add_argument("--calib", required=True)
    p.add_argument("--offset", type=float)
    with pytest.raises(SystemExit):
        p.parse_args(["--calibration", "f"])
    err = capsys.readouterr().err
    assert "unrecognized argument: --calibration" in err and "required" not in err
    args = p.parse_args(["--cal", "f", "--offset", "-1.5"])  # abbreviations, negative values
    assert args.calib == "f" and args.offset == -1.5


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_prints_its_help(capsys, name):
    """A help text with a stray % makes argparse print its own state instead of the help."""
    with pytest.raises(SystemExit) as exit_:
        main([name, "--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0 and out.startswith(f"usage: selfsup3d {name}")
    assert "option_strings" not in out


def test_demo_and_experiment_help(capsys):
    for name in ("demo", "experiment"):
        with pytest.raises(SystemExit):
            main([name, "--help"])
        out = capsys.readouterr().out
        assert out.startswith(f"usage: selfsup3d {name}")
        assert "smoke" in out and "poses/SS.txt" in out and "target_train" in out
