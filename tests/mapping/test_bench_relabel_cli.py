"""``selfsup3d bench-relabel`` on a folder that holds only some of KITTI's sequences."""

from __future__ import annotations

import pytest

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


def test_split_dev_runs_only_the_dev_sequences_with_the_named_noise(
    kitti_tracking_dir, tmp_path, capsys
):
    argv = ["--data", str(kitti_tracking_dir), "--split", "dev", "--noise", "trajectory"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "skipping 5 sequence(s)" in err and "0001, 0002, 0003, 0004, 0005" in err
    report = (tmp_path / "report.md").read_text()
    assert report.startswith("Noise model trajectory (") and "sequences 0000." in report


def test_split_heldout_without_its_sequences_exits_2(kitti_tracking_dir, tmp_path, capsys):
    argv = ["--data", str(kitti_tracking_dir), "--split", "heldout", "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "none of sequences 0006–0010" in capsys.readouterr().err


def test_split_and_sequences_exclude_each_other(kitti_tracking_dir, tmp_path, capsys):
    argv = ["--data", str(kitti_tracking_dir), "--split", "dev", "--sequences", "0000"]
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--out", str(tmp_path)])
    assert exit_.value.code == 2 and "not allowed with" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "says"),
    [("0000-zz", "'0000-zz' is not a sequence number or a range"), ("0003-0001", "empty range")],
)
def test_a_malformed_sequences_flag_is_named(kitti_tracking_dir, tmp_path, capsys, text, says):
    argv = ["--data", str(kitti_tracking_dir), "--sequences", text, "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--sequences: " in err[0] and says in err[0]
