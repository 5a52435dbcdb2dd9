"""service.exports.dataset_tar: the manifest it writes beside the KITTI object layout."""

from __future__ import annotations

import io
import json
import tarfile

from mapping.geometry.camera import Camera
from service.exports import dataset_tar
from service.store.records import FrameRecord


def _frame(index: int, ext: str | None) -> FrameRecord:
    return FrameRecord(
        session_id="s",
        index=index,
        timestamp=float(index),
        T_world_cam=[1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
        image_sha=None if ext is None else f"sha{index}",
        image_ext=ext,
        detections=[],
        source="precomputed",
        model_version=None,
        request_hash="",
        created=0.0,
    )


def _members(reviewed=None) -> dict[str, bytes]:
    camera = Camera.from_K([400.0, 0, 32, 0, 400.0, 16, 0, 0, 1], 64, 32)
    frames = [_frame(i, None if i == 2 else "png") for i in range(4)]
    images = ((f, b"image") for f in frames if f.image_ext)
    extra = {} if reviewed is None else {"reviewed": reviewed}
    data = b"".join(dataset_tar("s", 7, camera, frames, {}, images, **extra))
    members = {}
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        for member in tar.getmembers():
            f = tar.extractfile(member)
            if f is not None:
                members[member.name] = f.read()
    return members


def test_manifest_lists_reviewed_frames_sorted():
    members = _members(reviewed=[12, 3, 0, 3])
    manifest = json.loads(members["manifest.json"])
    assert manifest["reviewed_frames"] == [0, 3, 12]
    # What it carried before stays; a frame's files are its index, zero-padded to six digits.
    assert manifest["frames"] == [0, 1, 3] and manifest["frames_without_image"] == [2]
    assert manifest["revision"] == 7 and manifest["difficulty"] == "all"
    assert {"image_2/000003.png", "label_2/000003.txt", "calib/000003.txt"} <= set(members)


def test_manifest_without_reviews_has_an_empty_list():
    assert json.loads(_members()["manifest.json"])["reviewed_frames"] == []
