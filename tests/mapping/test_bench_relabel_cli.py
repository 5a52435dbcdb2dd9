"""``selfsup3d bench-relabel`` on a folder that holds only some of KITTI's sequences."""

from __future__ import annotations

from mapping.cli_bench_relabel import main


def test_sequences_without_calib_are_named_and_skipped(kitti_tracking_dir, tmp_path, capsys):
    assert main(["--data", str(kitti_tracking_dir), "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "skipping 10 sequence(s)" in err and "0001, 0002" in err
    assert "sequence 0000:" in err and (tmp_path / "report.md").is_file()


def test_a_named_sequence_without_calib_exits_2(kitti_tracking_dir, tmp_path, capsys):
    argv = ["--data", str(kitti_tracking_dir), "--sequences", "0000,0001", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sequence 0001 has no calib/0001.txt" in err[0]


def test_a_missing_data_folder_exits_2(tmp_path, capsys):
    assert main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "no such folder" in capsys.readouterr().err
