"""No Docker engine runs here, so the images are checked statically: everything they COPY
exists, and what they pip-install matches pyproject.toml (extras, pins, no torch in the
service image)."""

from __future__ import annotations

import re
import shlex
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


@pytest.mark.parametrize(
    ("name", "extra"), [("Dockerfile.service", "service"), ("Dockerfile.trainer", "trainer")]
)
def test_pip_installs_match_pyproject(name, extra):
    installs = pip_installs(DOCKER / name)
    targets = [t for args in installs for t in args if not t.startswith("-") and "://" not in t]
    local = [t for t in targets if t.startswith(".")]
    assert local == [f".[{extra}]"], f"{name} must install the package with its extra"
    assert extra in EXTRAS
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


def test_compose_builds_the_images_and_keeps_data_in_a_volume():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text(encoding="utf-8"))
    for service in compose["services"].values():
        context = (DOCKER / service["build"]["context"]).resolve()
        assert context == ROOT
        assert (context / service["build"]["dockerfile"]).is_file()
    svc = compose["services"]["service"]
    assert "data:/data" in svc["volumes"] and "data" in compose["volumes"]
    assert "SELFSUP3D_API_KEYS" in svc["environment"]
    dockerfile = dict(instructions(DOCKER / "Dockerfile.service"))
    assert "/data" in dockerfile["VOLUME"] and "serve" in dockerfile["CMD"]
