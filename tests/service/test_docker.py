"""No Docker engine runs here, so the images are checked without one: everything they COPY
exists, what they pip-install matches pyproject.toml (extras, pins, no torch in the service
image), and each image's documented command runs with only what the image holds — its
copied packages and the distributions its pip installs pull in — importable."""

from __future__ import annotations

import ast
import importlib.metadata
import json
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
EXTRAS = PYPROJECT["project"]["optional-dependencies"]


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    text = re.sub(r"\\\n", " ", path.read_text(encoding="utf-8"))
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def pip_installs(path: Path) -> list[list[str]]:
    runs = [args for word, args in instructions(path) if word == "RUN"]
    commands = [c.strip() for run in runs for c in run.split("&&")]
    return [shlex.split(c)[2:] for c in commands if c.startswith("pip install")]


def requirement_pins() -> dict[str, str]:
    pins = {}
    for req in PYPROJECT["project"]["dependencies"] + [r for v in EXTRAS.values() for r in v]:
        name = re.split(r"[<>=!~\[ ]", req, maxsplit=1)[0].lower()
        pins.setdefault(name, req.replace(" ", ""))
    return pins


@pytest.mark.parametrize("name", ["Dockerfile.service", "Dockerfile.trainer"])
def test_copied_paths_exist(name):
    copies = [args for word, args in instructions(DOCKER / name) if word == "COPY"]
    assert copies
    for args in copies:
        parts = [p for p in shlex.split(args) if not p.startswith("--")]
        for source in parts[:-1]:
            assert (ROOT / source).exists(), f"{name}: COPY {source} does not exist"


# The trainer image runs `selfsup3d demo`, which starts the labeling service: both extras.
IMAGE_EXTRAS = {"Dockerfile.service": ["service"], "Dockerfile.trainer": ["service", "trainer"]}


@pytest.mark.parametrize(("name", "extras"), IMAGE_EXTRAS.items())
def test_pip_installs_match_pyproject(name, extras):
    installs = pip_installs(DOCKER / name)
    targets = [t for args in installs for t in args if not t.startswith("-") and "://" not in t]
    local = [t for t in targets if t.startswith(".")]
    assert local == [f".[{','.join(extras)}]"], f"{name} must install the package with {extras}"
    assert set(extras) <= set(EXTRAS)
    pins = requirement_pins()
    for target in targets:
        if target.startswith("."):
            continue
        package = re.split(r"[<>=!~]", target, maxsplit=1)[0].lower()
        assert package in pins, f"{name} installs {package}, which pyproject.toml does not list"
        assert pins[package] == target, f"{name}: {target} != pyproject's {pins[package]}"


def test_service_image_has_no_torch():
    installs = " ".join(" ".join(a) for a in pip_installs(DOCKER / "Dockerfile.service"))
    assert "torch" not in installs
    service_reqs = EXTRAS["service"] + PYPROJECT["project"]["dependencies"]
    assert not any(r.lower().startswith("torch") for r in service_reqs)
    assert "onnxruntime" in " ".join(EXTRAS["service"])


def test_compose_runs_two_replicas_on_one_database_and_one_volume():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text(encoding="utf-8"))
    built = {name: spec for name, spec in compose["services"].items() if "build" in spec}
    for service in built.values():
        context = (DOCKER / service["build"]["context"]).resolve()
        assert context == ROOT
        assert (context / service["build"]["dockerfile"]).is_file()
    replicas = [spec for spec in built.values() if spec["build"]["dockerfile"].endswith("service")]
    assert len(replicas) == 2, "compose must run two service replicas"
    db = compose["services"]["db"]
    assert db["image"].startswith("postgres:") and "healthcheck" in db
    for svc in replicas:  # the same database, the same blob volume, started after the db
        assert "data:/data" in svc["volumes"] and "data" in compose["volumes"]
        assert "SELFSUP3D_API_KEYS" in svc["environment"]
        assert "@db:5432/" in svc["environment"]["SELFSUP3D_DATABASE_URL"]
        assert svc["depends_on"]["db"]["condition"] == "service_healthy"
    assert replicas[0]["environment"] == replicas[1]["environment"]
    ports = {p.split(":")[0] for svc in replicas for p in svc["ports"]}
    assert len(ports) == 2, "each replica on its own host port"
    dockerfile = dict(instructions(DOCKER / "Dockerfile.service"))
    assert "/data" in dockerfile["VOLUME"] and "serve" in dockerfile["CMD"]


# ---------------------------------------------------------------------------------------------
# Each image's documented command, with only what the image holds
# ---------------------------------------------------------------------------------------------

PROJECT_PACKAGES = {"selfsup3d", "mapping", "service", "trainer"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(req: str) -> str:
    return _norm(re.split(r"[<>=!~;\[ (]", req.strip(), maxsplit=1)[0])


def image_requirements(name: str) -> list[str]:
    """The requirement strings an image's pip installs name (the package's extras expanded)."""
    reqs: list[str] = []
    for args in pip_installs(DOCKER / name):
        for target in (t for t in args if not t.startswith("-") and "://" not in t):
            if target.startswith("."):
                extras = re.fullmatch(r"\.(?:\[(.*)\])?", target).group(1) or ""
                reqs += PYPROJECT["project"]["dependencies"]
                pending = [e.strip() for e in extras.split(",") if e.strip()]
                while pending:
                    for req in EXTRAS[pending.pop()]:
                        inner = re.fullmatch(r"selfsup3d\[(.*)\]", req)
                        if inner:
                            pending += inner.group(1).split(",")
                        else:
                            reqs.append(req)
            else:
                reqs.append(target)
    return reqs


def installed_distributions(reqs: list[str]) -> set[str]:
    """The distributions pip would install for ``reqs``: their closure over what each one
    requires (from the metadata of this environment, which installed the same extras)."""
    seen: set[str] = set()
    pending = [_requirement_name(r) for r in reqs]
    while pending:
        dist = pending.pop()
        if dist in seen:
            continue
        seen.add(dist)
        try:
            requires = importlib.metadata.requires(dist) or []
        except importlib.metadata.PackageNotFoundError:
            continue
        pending += [_requirement_name(r) for r in requires if "extra ==" not in r]
    return seen


def copied_packages(name: str) -> set[str]:
    copies = [args for word, args in instructions(DOCKER / name) if word == "COPY"]
    sources = [p for args in copies for p in shlex.split(args)[:-1] if not p.startswith("--")]
    return {Path(p).parts[0] for p in sources} & PROJECT_PACKAGES


def documented_commands(name: str) -> set[str]:
    """The ``selfsup3d`` commands an image's header, its CMD and compose.yaml document."""
    text = (DOCKER / name).read_text(encoding="utf-8")
    image = re.search(r"-t (\S+)", text).group(1)
    commands = set(re.findall(rf"{re.escape(image)} selfsup3d ([a-z-]+)", text))
    cmd = json.loads(dict(instructions(DOCKER / name))["CMD"])
    commands |= {cmd[1]} if cmd[0] == "selfsup3d" and not cmd[1].startswith("-") else set()
    compose = (DOCKER / "compose.yaml").read_text(encoding="utf-8")
    for service, spec in yaml.safe_load(compose)["services"].items():
        if "build" in spec and spec["build"]["dockerfile"].endswith(name):
            commands |= set(re.findall(rf"run {service} selfsup3d ([a-z-]+)", compose))
    return commands


def command_modules(command: str) -> set[str]:
    """The modules a command runs: its own and, for the commands that start the labeling
    service as a subprocess (``trainer.service_process``), those of ``serve``."""
    from selfsup3d.cli import COMMANDS

    modules = {"selfsup3d.cli", COMMANDS[command][0]}
    closure = import_closure(modules)
    process = (ROOT / "trainer" / "service_process.py").read_text(encoding="utf-8")
    if "trainer.service_process" in closure:
        assert '"selfsup3d.cli", "serve"' in process
        modules |= command_modules("serve")
    return modules


def _imports_of(path: Path) -> set[str]:
    """Every absolute import in a file, lazy ones inside functions too, except those guarded
    by ``except ImportError`` (optional)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    optional = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
            isinstance(h.type, ast.Name) and h.type.id in {"ImportError", "ModuleNotFoundError"}
            for h in node.handlers
        ):
            optional |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in optional:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def _module_path(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def import_closure(modules: set[str]) -> set[str]:
    """``modules`` and every module they import, followed through the project's files."""
    seen: set[str] = set()
    pending = list(modules)
    while pending:
        module = pending.pop()
        if module in seen:
            continue
        seen.add(module)
        path = _module_path(module) if module.split(".")[0] in PROJECT_PACKAGES else None
        if path is not None:
            pending += sorted(_imports_of(path))
    return seen


def _allowed_top_levels(name: str) -> set[str]:
    dists = installed_distributions(image_requirements(name))
    allowed = set(copied_packages(name))
    for top, owners in importlib.metadata.packages_distributions().items():
        if any(_norm(o) in dists for o in owners) and top not in PROJECT_PACKAGES:
            allowed.add(top)
    return allowed


@pytest.mark.parametrize("name", ["Dockerfile.service", "Dockerfile.trainer"])
def test_documented_commands_import_only_what_the_image_holds(name):
    """Statically: every module the image's documented commands import (lazy imports too) is
    in a package the image copies or a distribution its pip installs pull in."""
    commands = documented_commands(name)
    assert commands, f"{name}: no documented selfsup3d command"
    allowed = _allowed_top_levels(name) | set(sys.stdlib_module_names) | {"__future__"}
    for command in sorted(commands):
        closure = import_closure(command_modules(command))
        missing = sorted({m.split(".")[0] for m in closure} - allowed)
        assert not missing, f"{name}: `selfsup3d {command}` imports {missing}, not in the image"


BLOCKER = """
import importlib, importlib.machinery, sys
allowed = set(sys.argv[1].split(","))
def private_stdlib(top):  # _sysconfigdata_…, C parts of the standard library
    spec = importlib.machinery.PathFinder.find_spec(top)
    return top.startswith("_") and (spec is None or "site-packages" not in str(spec.origin))
class Block:
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if top in allowed or top in sys.stdlib_module_names or top == "__future__":
            return None
        if not private_stdlib(top):
            raise ModuleNotFoundError(f"No module named {top!r} (not in the image)", name=top)
sys.meta_path.insert(0, Block())
for module in sys.argv[3].split(","):
    if module.split(".")[0] in allowed:  # what the static test already checked
        importlib.import_module(module)
from selfsup3d.cli import main
sys.exit(main([sys.argv[2], "--help"]))
"""


@pytest.mark.parametrize("name", ["Dockerfile.service", "Dockerfile.trainer"])
def test_documented_commands_run_with_only_what_the_image_holds(name):
    """In a fresh interpreter that can import nothing the image lacks: every project module
    the documented commands reach imports, and ``selfsup3d COMMAND --help`` runs."""
    allowed = _allowed_top_levels(name)
    for command in sorted(documented_commands(name)):
        closure = import_closure(command_modules(command))
        project = sorted(m for m in closure if _module_path(m) is not None)
        r = subprocess.run(
            [sys.executable, "-c", BLOCKER, ",".join(sorted(allowed)), command, ",".join(project)],
            cwd=ROOT, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert r.returncode == 0, f"{name}: selfsup3d {command} --help: {r.stderr[-800:]}"
        assert r.stdout.startswith(f"usage: selfsup3d {command}")
