"""``selfsup3d relabel`` end to end on real KITTI poses/labels (sequence 0000, carried)."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from mapping.benchmark.simulate import SimulatedDetector
from mapping.cli_relabel import main
from mapping.contracts.kitti import (
    read_object_labels,
    read_poses,
    read_projection,
    read_tracking_labels,
    write_object_labels,
    write_tracking_labels,
)
from mapping.geometry.camera import Camera

FRAMES = 154  # the whole sequence: its cars appear from frame ~110 on


@pytest.fixture(scope="module")
def drive(tmp_path_factory, kitti_tracking_dir):
    """Sequence 0000: calib, poses and simulated detections."""
    root = tmp_path_factory.mktemp("drive")
    shutil.copy(kitti_tracking_dir / "calib" / "0000.txt", root / "calib.txt")
    lines = (kitti_tracking_dir / "poses" / "0000.txt").read_text().splitlines()[:FRAMES]
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    gt = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    camera = Camera(read_projection(root / "calib.txt"), 1242, 375)
    det = SimulatedDetector(camera, seed=0)
    (root / "dets").mkdir()
    for k in range(FRAMES):
        if k != 7:  # frame 7 has no file: no detections
            write_object_labels(root / "dets" / f"{k:06d}.txt", det.detect(gt.get(k, [])))
    return root


def args(root, out, *extra):
    return ["--calib", str(root / "calib.txt"), "--poses", str(root / "poses.txt"),
            "--detections", str(root / "dets"), "--out", str(out), "--quiet", *extra]  # fmt: skip


def test_relabel_writes_one_file_per_pose_and_landmarks(drive, tmp_path):
    out = tmp_path / "out"
    assert main(args(drive, out)) == 0
    files = sorted(p.name for p in out.glob("*.txt"))
    assert files == [f"{k:06d}.txt" for k in range(FRAMES)]
    labels = [read_object_labels(out / f) for f in files]
    assert sum(map(len, labels)) > 0
    assert all(d.score is not None and 0 <= d.score <= 1 for frame in labels for d in frame)
    landmarks = json.loads((out / "landmarks.json").read_text())
    assert landmarks["revision"] == FRAMES and landmarks["landmarks"]
    assert {"id", "status", "location_world", "n_obs"} <= set(landmarks["landmarks"][0])
    assert len(read_poses(drive / "poses.txt")) == FRAMES


def test_image_size_default_and_flag(drive, tmp_path):
    assert main(args(drive, tmp_path / "a", "--image-size", "1242", "375")) == 0
    assert main(args(drive, tmp_path / "b", "--image-size", "0", "375")) == 2


def _corrupt(drive, tmp_path, name, text):
    bad = tmp_path / "bad"
    shutil.copytree(drive, bad)
    (bad / name).write_text(text)
    return bad


def test_malformed_detection_file_names_file_and_line(drive, tmp_path, capsys):
    good = (drive / "dets" / "000130.txt").read_text().splitlines()
    bad = _corrupt(drive, tmp_path, "dets/000130.txt", "\n".join([good[0], "Car 0 0 x"]) + "\n")
    assert main(args(bad, tmp_path / "out")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "000130.txt:2" in err[0]


def test_non_rotation_pose_names_line(drive, tmp_path, capsys):
    lines = (drive / "poses.txt").read_text().splitlines()
    lines[4] = " ".join(["2", *lines[4].split()[1:]])
    bad = _corrupt(drive, tmp_path, "poses.txt", "\n".join(lines) + "\n")
    assert main(args(bad, tmp_path / "out")) == 2
    assert "poses.txt:5" in capsys.readouterr().err


def test_more_detection_files_than_poses(drive, tmp_path, capsys):
    bad = _corrupt(drive, tmp_path, f"dets/{FRAMES + 5:06d}.txt", "")
    assert main(args(bad, tmp_path / "out")) == 2
    assert f"{FRAMES + 5:06d}.txt" in capsys.readouterr().err


def test_missing_inputs(drive, tmp_path, capsys):
    assert main(["--calib", str(tmp_path / "nope.txt"), "--poses", str(drive / "poses.txt"),
                 "--detections", str(drive / "dets"), "--out", str(tmp_path / "o")]) == 2  # fmt: skip
    assert "nope.txt" in capsys.readouterr().err


def test_images_are_used(drive, tmp_path):
    import cv2

    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for k in range(115, 125):  # frames without an image get no descriptors
        cv2.imwrite(
            str(images / f"{k:06d}.png"), rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
        )
    assert main(args(drive, tmp_path / "out", "--images", str(images))) == 0
    assert len(list((tmp_path / "out").glob("*.txt"))) == FRAMES


def test_detection_files_without_leading_zeros_are_read(drive, tmp_path):
    """``0.txt, 1.txt, …`` name the same frames as ``000000.txt, …``: the same labels."""
    odd = tmp_path / "odd"
    shutil.copytree(drive, odd)
    for path in (odd / "dets").glob("*.txt"):
        path.rename(path.with_name(f"{int(path.stem)}.txt"))
    assert main(args(drive, tmp_path / "zeros")) == 0
    assert main(args(odd, tmp_path / "plain")) == 0
    for k in range(FRAMES):
        name = f"{k:06d}.txt"
        assert (tmp_path / "plain" / name).read_text() == (tmp_path / "zeros" / name).read_text()
    assert json.loads((tmp_path / "plain" / "landmarks.json").read_text())["landmarks"]


def test_two_files_of_one_frame_are_refused(drive, tmp_path, capsys):
    both = tmp_path / "both"
    shutil.copytree(drive, both)
    shutil.copy(both / "dets" / "000130.txt", both / "dets" / "130.txt")
    assert main(args(both, tmp_path / "out")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frame 130 also has" in err[0]


@pytest.mark.parametrize("content", [[], ["000000.json", "readme.md"]])
def test_a_folder_without_detection_files_exits_2(drive, tmp_path, capsys, content):
    empty = tmp_path / "empty"
    shutil.copytree(drive, empty, ignore=shutil.ignore_patterns("dets"))
    (empty / "dets").mkdir()
    for name in content:
        (empty / "dets" / name).write_text("{}")
    assert main(args(empty, tmp_path / "out")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no detection files NNNNNN.txt" in err[0]
    assert not (tmp_path / "out").exists()


def test_an_unknown_flag_is_named(drive, tmp_path, capsys):
    argv = args(drive, tmp_path / "out")
    argv[argv.index("--calib")] = "--calibration"
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "unrecognized argument: --calibration" in err and "required" not in err


def test_the_summary_says_how_many_detections_the_map_took_in(drive, tmp_path, capsys):
    assert main(args(drive, tmp_path / "out")) == 0
    read = sum(len(read_object_labels(p)) for p in (drive / "dets").glob("*.txt"))
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("the map took in ") and line.split(" of ")[1].startswith(f"{read} ")
    # Detections written behind the camera (z flipped, a sign error upstream) are all
    # ignored, and the line says why instead of a bare "(0 landmarks)".
    flipped = tmp_path / "flipped"
    shutil.copytree(drive, flipped)
    for p in (flipped / "dets").glob("*.txt"):
        dets = read_object_labels(p)
        write_object_labels(p, [d.with_(location=(*d.location[:2], -d.location[2])) for d in dets])
    assert main(args(flipped, tmp_path / "out2")) == 0
    err = capsys.readouterr().err
    assert f"the map took in 0 of {read} detections; it ignored " in err
    assert _ignored(err.strip().splitlines()[-1])["behind the camera (location z <= 0)"] > 0
    # Each rule counts what it refused (a detection by the first rule it breaks): here the
    # first detection of 20 frames turned into a van, the others given score 0.1.
    mixed = tmp_path / "mixed"
    shutil.copytree(drive, mixed)
    vans = low = 0
    for p in sorted((mixed / "dets").glob("*.txt"))[-20:]:
        dets = read_object_labels(p)
        vans, low = vans + min(len(dets), 1), low + max(len(dets) - 1, 0)
        changed = [d.with_(type="Van") for d in dets[:1]] + [d.with_(score=0.1) for d in dets[1:]]
        write_object_labels(p, changed)
    assert vans > 0 and low > 0
    assert main(args(mixed, tmp_path / "out3")) == 0
    ignored = _ignored(capsys.readouterr().err.strip().splitlines()[-1])
    assert ignored["of types other than association.classes (Car)"] == vans
    assert ignored["scoring below association.score_threshold (0.3)"] >= low


def _ignored(line: str) -> dict[str, int]:
    """The summary line's counts of ignored detections, by rule."""
    counts = line.split("; it ignored ")[1]
    return {why: int(n) for n, why in re.findall(r"(\d+) ([^,]+(?:\([^)]*\))?)(?:, |$)", counts)}


def test_detections_that_score_lower_are_labelled_and_the_summary_says_how(drive, tmp_path, capsys):
    """The same detections at 0.6× their scores (a detector whose scores run lower): the map
    scales its thresholds to the drive, labels the same cars, and says so in one line."""
    assert main(args(drive, tmp_path / "out")) == 0
    assert "score lower" not in capsys.readouterr().err
    low = tmp_path / "low"
    shutil.copytree(drive, low)
    for p in (low / "dets").glob("*.txt"):
        write_object_labels(p, [d.with_(score=0.6 * d.score) for d in read_object_labels(p)])

    def cars(out):
        return sum(len(read_object_labels(p)) for p in out.glob("0*.txt"))

    assert main(args(low, tmp_path / "low_out")) == 0
    err = capsys.readouterr().err
    assert "this drive's detections score lower than the label thresholds assume" in err
    assert cars(tmp_path / "low_out") >= 0.8 * cars(tmp_path / "out") > 0
    # With the thresholds as given, none reaches confirm_score 0.7 or passthrough_score 0.8;
    # with parallax confirmation (opt-in), the parked cars it confirms are labelled.
    config = tmp_path / "off.json"
    config.write_text(json.dumps({"calibration": {"score_scale_landmarks": 0}}))
    assert main(args(low, tmp_path / "off_out", "--config", str(config))) == 0
    config.write_text(
        json.dumps({
            "calibration": {"score_scale_landmarks": 0},
            "labels": {"parallax_confirmation": True},
        })
    )  # fmt: skip
    assert main(args(low, tmp_path / "parallax_out", "--config", str(config))) == 0
    assert (
        cars(tmp_path / "out") > cars(tmp_path / "parallax_out") > cars(tmp_path / "off_out") == 0
    )


def _tracking_file(drive, path, frames=None):
    """The drive's per-frame detection files as one KITTI tracking-layout file."""
    frames = frames or {
        int(p.stem): read_object_labels(p) for p in sorted((drive / "dets").glob("*.txt"))
    }
    tracked = {k: [d.with_(track_id=i) for i, d in enumerate(dets)] for k, dets in frames.items()}
    write_tracking_labels(path, tracked, with_score=True)
    return path


def test_a_tracking_layout_file_gives_the_folders_labels(drive, tmp_path):
    """One file of ``frame track_id …`` lines (a tracker's output, KITTI tracking labels) is
    read as the same detections as the per-frame folder: byte-identical labels."""
    tracking = _tracking_file(drive, tmp_path / "tracked.txt")
    assert main(args(drive, tmp_path / "folder")) == 0
    argv = args(drive, tmp_path / "file")
    argv[argv.index("--detections") + 1] = str(tracking)
    assert main(argv) == 0
    for k in range(FRAMES):
        name = f"{k:06d}.txt"
        assert (tmp_path / "file" / name).read_text() == (tmp_path / "folder" / name).read_text()
    assert sum(1 for p in (tmp_path / "file").glob("0*.txt") if p.read_text()) > 0


@pytest.mark.parametrize(
    "content, says",
    [
        (None, f"frame {FRAMES + 3} has no matching line"),  # a frame beyond the poses
        ("", "no detections (KITTI tracking layout"),
        ("3 0 Car 0 0 x\n", "tracked.txt:1"),
    ],
)
def test_a_bad_tracking_file_exits_2_naming_it(drive, tmp_path, capsys, content, says):
    path = tmp_path / "tracked.txt"
    if content is None:
        _tracking_file(drive, path, {3: read_object_labels(drive / "dets" / "000130.txt"),
                                     FRAMES + 3: read_object_labels(drive / "dets" / "000131.txt")})  # fmt: skip
    else:
        path.write_text(content)
    argv = args(drive, tmp_path / "out")
    argv[argv.index("--detections") + 1] = str(path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tracked.txt" in err[0] and says in err[0]
    assert not (tmp_path / "out").exists()


def test_missing_detections_path_exits_2(drive, tmp_path, capsys):
    argv = args(drive, tmp_path / "out")
    argv[argv.index("--detections") + 1] = str(tmp_path / "nowhere")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere: not found" in err[0]


def test_difficulty_writes_the_labels_of_that_level(drive, tmp_path, capsys):
    every, easy = tmp_path / "all", tmp_path / "easy"
    assert main(args(drive, every)) == 0
    assert main(args(drive, easy, "--difficulty", "easy")) == 0
    n_all = n_easy = 0
    for k in range(FRAMES):
        labels = read_object_labels(every / f"{k:06d}.txt")
        kept = read_object_labels(easy / f"{k:06d}.txt")
        n_all, n_easy = n_all + len(labels), n_easy + len(kept)
        want = [d for d in labels if d.height_px >= 40 and d.occluded == 0 and d.truncated <= 0.15]
        assert [d.bbox for d in kept] == [d.bbox for d in want]
    assert 0 < n_easy < n_all  # the drive has hard cars too
    with pytest.raises(SystemExit):
        main(args(drive, tmp_path / "x", "--difficulty", "extreme"))
    assert "invalid choice: 'extreme'" in capsys.readouterr().err
