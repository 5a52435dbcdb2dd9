"""The committed API contract, the no-torch rule, settings and the serve CLI's fail-fast."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service.config import DEFAULT_MODEL_PATH, Settings, parse_api_keys
from service.main import openapi_json
from tests.service.conftest import AUTH_A, CAMERA_JSON, ServerProcess

ROOT = Path(__file__).resolve().parents[2]


def test_openapi_matches_the_committed_contract():
    """Regenerate after an intended change: python -m service.main --openapi > service/openapi.json"""
    committed = (ROOT / "service" / "openapi.json").read_text(encoding="utf-8")
    current = openapi_json()
    assert json.loads(current) == json.loads(committed), (
        "the API changed: review it, then run "
        "'.venv/bin/python -m service.main --openapi > service/openapi.json'"
    )


def test_every_service_module_imports_with_torch_blocked():
    code = (
        "import sys, importlib, pkgutil\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'trainer'):\n"
        "            raise ImportError('blocked: ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import service\n"
        "names = [m.name for m in pkgutil.walk_packages(service.__path__, 'service.')]\n"
        "for name in names:\n"
        "    importlib.import_module(name)\n"
        "assert 'torch' not in sys.modules\n"
        "print(len(names))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True
    )
    assert int(out.stdout) >= 20  # every module was found and imported


def test_api_keys_parse_and_never_show():
    assert parse_api_keys("a:t1, b:t2") == {"a": "t1", "b": "t2"}
    assert parse_api_keys("") == {}
    for bad in ("secretA", "secretA:t1,secretA:t2", ":t", "secretA:"):
        with pytest.raises(ValueError) as info:
            parse_api_keys(bad)
        assert "secretA" not in str(info.value)
    settings = Settings(api_keys="secret-key-123:tenant")
    assert "secret-key-123" not in repr(settings) and "secret-key-123" not in str(settings)


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("SELFSUP3D_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SELFSUP3D_MAX_BODY_BYTES", "1234")
    monkeypatch.setenv("SELFSUP3D_API_KEYS", "k1:a")
    s = Settings()
    assert s.data_dir == tmp_path and s.max_body_bytes == 1234 and s.tenants_by_key == {"k1": "a"}
    monkeypatch.setenv("SELFSUP3D_INFERENCE_SLOTS", "0")
    with pytest.raises(ValueError, match="inference_slots"):
        Settings()


def _serve(env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if not k.startswith("SELFSUP3D_")}
    full.update(env)
    return subprocess.run(
        [sys.executable, "-m", "selfsup3d.cli", "serve", *args],
        cwd=ROOT, env=full, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def test_serve_fails_fast_with_a_clear_message(tmp_path, model_path):
    r = _serve({"SELFSUP3D_DATA_DIR": str(tmp_path)})
    assert r.returncode == 2 and "no API keys configured" in r.stderr
    keys = {"SELFSUP3D_API_KEYS": "k:t", "SELFSUP3D_DATA_DIR": str(tmp_path)}
    r = _serve(keys, "--model", str(tmp_path / "missing.onnx"))
    assert r.returncode == 2 and "model file not found" in r.stderr
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    r = _serve(keys, "--model", str(tmp_path / "bad.onnx"))
    assert r.returncode == 2 and "cannot start" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _serve(dict(keys, SELFSUP3D_PORT="99999"))
    assert r.returncode == 2 and "port" in r.stderr
    assert "k:t" not in r.stderr


@pytest.mark.skipif(DEFAULT_MODEL_PATH.exists(), reason="a default model is shipped")
def test_serve_without_any_model_says_so(tmp_path):
    r = _serve({"SELFSUP3D_API_KEYS": "k:t", "SELFSUP3D_DATA_DIR": str(tmp_path)})
    assert r.returncode == 2 and "no model" in r.stderr


def test_keys_are_never_logged(tmp_path, model_path):
    log = tmp_path / "server.log"
    server = ServerProcess(tmp_path / "store", model_path, log=log, log_level="debug").start()
    try:
        with httpx.Client(base_url=server.url, headers=AUTH_A) as c:
            sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
            c.get(f"/v1/sessions/{sid}")
            c.get("/v1/sessions/unknown")
        httpx.get(server.url + "/v1/sessions", headers={"Authorization": "Bearer wrong-key-xyz"})
    finally:
        server.stop()
    text = log.read_text(errors="replace")
    assert "GET /v1/sessions/" in text  # the access log was written at all
    assert "key-a" not in text and "key-b" not in text and "wrong-key-xyz" not in text
