"""The ``selfsup3d synth`` subcommand: outputs, and exit code 2 with a reason on bad input."""

from __future__ import annotations

import subprocess
import sys

import cv2
import pytest

from mapping.contracts.kitti import read_object_labels
from trainer.synth.cli import main


def test_dataset_command_writes_kitti_layout(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["dataset", "--domain", "heldout", "--frames", "2", "--out", str(out)]
    argv += ["--width", "310", "--height", "94", "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    assert "wrote 2 frames" in capsys.readouterr().out
    image = cv2.imread(str(out / "image_2" / "000001.png"))
    assert image.shape == (94, 310, 3)
    read_object_labels(out / "label_2" / "000001.txt")
    assert (out / "manifest.json").is_file()


def test_preview_command_writes_png(tmp_path):
    out = tmp_path / "sheet.png"
    argv = ["preview", "--domain", "target", "--out", str(out), "--count", "2"]
    assert main([*argv, "--width", "414", "--height", "125"]) == 0
    sheet = cv2.imread(str(out))
    assert sheet.shape == (125, 828, 3)


@pytest.mark.parametrize(
    ("argv", "reason"),
    [
        (["dataset", "--frames", "0", "--out", "x"], "--frames"),
        (["dataset", "--frames", "2", "--out", "x", "--width", "100"], "--width and --height"),
        (["dataset", "--frames", "2", "--out", "x", "--domain", "mars"], "--domain"),
        (["sequences", "--count", "1", "--frames", "2", "--out", "x", "--fps", "0"], "--fps"),
        (["preview", "--out", "sheet.jpg"], "--out"),
    ],
)
def test_bad_arguments_exit_2_with_a_reason(argv, reason, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    assert reason in capsys.readouterr().err


def test_out_must_not_be_a_file(tmp_path, capsys):
    path = tmp_path / "file"
    path.write_text("x")
    assert main(["dataset", "--frames", "1", "--out", str(path)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_synth_imports_no_torch():
    code = "import sys, trainer.synth.cli, trainer.synth; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "False", result.stderr
