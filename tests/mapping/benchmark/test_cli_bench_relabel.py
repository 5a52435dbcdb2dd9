"""``selfsup3d bench-relabel`` on a folder that holds only some of KITTI's sequences."""

from __future__ import annotations

import json

import pytest

from mapping.benchmark.cli_bench_relabel import main
from mapping.benchmark.simulate import NOISE_MODELS, drive_detections
from mapping.contracts.kitti import (
    read_poses,
    read_projection,
    read_tracking_labels,
    write_object_labels,
    write_tracking_labels,
)
from mapping.geometry.camera import Camera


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


def _sections(report: str) -> list[str]:
    return [line.split(" (")[0].removeprefix("## ") for line in report.splitlines()
            if line.startswith("## ")]  # fmt: skip


def _overview_rows(report: str) -> list[str]:
    table = report.split("Relabel per scored set")[1].split("\n\n")[1]
    return [row.split(" | ")[0].removeprefix("| ") for row in table.splitlines()[2:]]


def test_the_report_scores_every_set_the_headline_first(kitti_tracking_dir, tmp_path):
    """All in view leads the overview and the sections by default, --headline names another;
    results.json says which and holds every set."""
    common = ["--data", str(kitti_tracking_dir), "--sequences", "0000", "--noise", "harsh"]
    assert main([*common, "--out", str(tmp_path / "a")]) == 0
    assert main([*common, "--headline", "hard", "--out", str(tmp_path / "b")]) == 0
    sets = ["all in view", "KITTI easy", "KITTI moderate", "KITTI hard"]
    report = (tmp_path / "a" / "report.md").read_text()
    assert _sections(report) == _overview_rows(report) == sets
    assert "all in view: box ≥ 25 px, occlusion ≤ 2, any truncation" in report
    assert "levels 1, 2 in all in view" in report
    assert "### relabel (all in view, all cars, sequences 0000)" in report
    first = [sets[3], *sets[:3]]
    report = (tmp_path / "b" / "report.md").read_text()
    assert _sections(report) == _overview_rows(report) == first
    assert "### relabel (KITTI hard, all cars, sequences 0000)" in report
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("a", "b"))
    assert (a["headline"], b["headline"]) == ("all_in_view", "hard")
    assert (
        list(a["evaluations"]) == list(a["tracks"]) == ["all_in_view", "easy", "moderate", "hard"]
    )
    assert list(b["evaluations"]) == ["hard", "all_in_view", "easy", "moderate"]
    for key, methods in a["evaluations"].items():  # the same figures, in another order
        assert methods["relabel"]["all"]["tp"] == b["evaluations"][key]["relabel"]["all"]["tp"]
    tracks = a["tracks"]["all_in_view"]["relabel"]
    assert set(tracks) == {"0.5", "0.7"}
    assert 0 <= tracks["0.7"]["all"]["covered"] <= tracks["0.5"]["all"]["covered"]


def _write_detections(folder, name, detections, layout) -> None:
    """A drive's detections as relabel reads them: ``folder/NAME/NNNNNN.txt`` per frame
    (frames without detections get no file), or one tracking-layout ``folder/NAME.txt``."""
    folder.mkdir(parents=True)
    if layout == "tracking":
        write_tracking_labels(folder / f"{name}.txt", dict(enumerate(detections)), True)
        return
    (folder / name).mkdir()
    for k, dets in enumerate(detections):
        if dets:
            write_object_labels(folder / name / f"{k:06d}.txt", dets, with_score=True)


@pytest.mark.parametrize("layout", ["folder", "tracking"])
def test_a_real_detectors_detections_replace_the_simulated_ones(
    kitti_tracking_dir, tmp_path, capsys, layout
):
    """The simulated detector's own detections, written as files (six decimals; per frame
    or as one tracking-layout file), give the simulated run's counts, and each detection's
    track comes from the car it matches, so association purity is measured too."""
    camera = Camera.from_P(read_projection(kitti_tracking_dir / "calib" / "0000.txt"), 1242, 375)
    poses = read_poses(kitti_tracking_dir / "poses" / "0000.txt")
    gt = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    # The benchmark's seed for sequence 0000 at --seed 0 is 0 * 1000 + 0.
    detections = drive_detections(camera, poses, gt, NOISE_MODELS["harsh"], 0)
    _write_detections(tmp_path / "dets", "0000", detections, layout)
    common = ["--data", str(kitti_tracking_dir), "--sequences", "0000"]
    assert main([*common, "--noise", "harsh", "--out", str(tmp_path / "sim")]) == 0
    assert (
        main([*common, "--detections", str(tmp_path / "dets"), "--out", str(tmp_path / "files")])
        == 0
    )
    sim, files = (
        json.loads((tmp_path / d / "results.json").read_text())["evaluations"]
        for d in ("sim", "files")
    )
    for gt_set in sim:
        for method in ("single@high", "single@low", "relabel"):
            for key in ("tp", "fp", "n_gt"):
                assert files[gt_set][method]["all"][key] == sim[gt_set][method]["all"][key]
    assert files["all_in_view"]["relabel"]["all"]["tp"] > 0
    report = (tmp_path / "files" / "report.md").read_text()
    assert report.startswith(f"Detections from {tmp_path / 'dets'}; sequences 0000.")
    purity = float(report.split("Association purity: detections ")[1].split()[0])
    assert 0.9 < purity <= 1.0


def test_detections_with_noise_or_without_the_sequence_exit_2(kitti_tracking_dir, tmp_path, capsys):
    (tmp_path / "dets" / "0003").mkdir(parents=True)
    common = ["--data", str(kitti_tracking_dir), "--out", str(tmp_path / "out")]
    dets = ["--detections", str(tmp_path / "dets")]
    assert main([*common, *dets, "--noise", "harsh"]) == 2
    assert "--noise: not with --detections" in capsys.readouterr().err
    assert main([*common, *dets, "--sequences", "0000"]) == 2
    assert "no detections of sequence 0000" in capsys.readouterr().err
    assert main([*common, *dets]) == 2  # the split's only sequence here, 0000, has none
    assert "no sequence folder NNNN/ or tracking file NNNN.txt" in capsys.readouterr().err
    (tmp_path / "dets" / "0000").mkdir()
    assert main([*common, *dets, "--sequences", "0000"]) == 2  # a folder without files
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no detection files NNNNNN.txt" in err[0]
    (tmp_path / "dets" / "0000.txt").write_text("")  # and a tracking file beside it
    assert main([*common, *dets, "--sequences", "0000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "both 0000/ and 0000.txt hold detections" in err[0]
