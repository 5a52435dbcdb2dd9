"""``selfsup3d finetune`` input errors: one line and exit code 2, never a stack trace."""

from __future__ import annotations

from trainer.cli_finetune import main
from trainer.service_process import free_port


def test_unreachable_server_and_missing_key(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SELFSUP3D_API_KEY", raising=False)
    argv = ["--from-server", f"http://127.0.0.1:{free_port()}", "--sessions", "s1"]
    argv += [
        "--init",
        str(tmp_path / "run"),
        "--source",
        str(tmp_path),
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(argv) == 2
    assert "no API key" in capsys.readouterr().err
    assert main([*argv, "--api-key", "k"]) == 2
    assert "cannot reach" in capsys.readouterr().err
