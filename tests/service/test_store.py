"""The embedded store: version-checked commits, blobs, cascade deletes; images and poses."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import InvalidInput
from service.images import decode_image
from service.sessions import parse_pose
from service.store import FrameRecord, NotFound, Store, VersionConflict, decode_state, encode_state
from tests.service.conftest import image_bytes


def _frame(session_id: str, index: int) -> FrameRecord:
    return FrameRecord(session_id, index, 0.1 * index, np.eye(4).ravel().tolist(), None, None,
                       [], "precomputed", None, f"h{index}", 0.0)  # fmt: skip


@pytest.mark.parametrize("fsync", [True, False])
def test_commit_checks_the_version(tmp_path, fsync):
    store = Store(tmp_path, fsync=fsync)
    store.create_session("s", "t", "n", "stream", "open", {"P": [1] * 12}, {}, {"m": 0})
    v1 = store.commit_frames("s", 0, [_frame("s", 0)], {"m": 1}, 1)
    assert v1 == 1 and store.load_map_state("s") == (1, {"m": 1})
    with pytest.raises(VersionConflict):  # a writer that read version 0 lost the race
        store.commit_frames("s", 0, [_frame("s", 1)], {"m": 99}, 2)
    assert store.frame_indices("s") == [0] and store.load_map_state("s")[1] == {"m": 1}
    assert store.get_session("s").frame_count == 1 and store.get_session("s").map_revision == 1
    # a second Store on the same files (another process) sees the same rows
    other = Store(tmp_path)
    assert other.get_frame("s", 0).timestamp == 0.0
    store.delete_session("s")
    with pytest.raises(NotFound):
        other.get_frame("s", 0)
    with pytest.raises(NotFound):
        store.commit_frames("s", 1, [], {}, 0)


def test_blobs_are_content_addressed(tmp_path):
    store = Store(tmp_path)
    sha = store.put_blob(b"abc")
    assert store.put_blob(b"abc") == sha and store.get_blob(sha) == b"abc"
    assert not list(store.blob_path(sha).parent.glob(".tmp-*"))


def test_state_round_trip():
    state = {"landmarks": [{"id": 1, "x": [0.5, 1.25]}], "revision": 3}
    assert decode_state(encode_state(state)) == state


def test_decode_image_checks(rng):
    png, jpeg = image_bytes(rng), image_bytes(rng, ".jpg")
    assert decode_image(png)[1] == "png" and decode_image(jpeg)[1] == "jpg"
    for bad in (
        b"",
        b"GIF89a....",
        png[:-20],
        jpeg[:-2],
        b"\x89PNG\r\n\x1a\n" + b"0" * 50 + b"IEND",
    ):
        with pytest.raises(InvalidInput) as info:
            decode_image(bad)
        assert info.value.field == "image"


def test_parse_pose():
    T = parse_pose(np.eye(4)[:3].ravel())
    assert np.array_equal(T, np.eye(4))
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1, 2, 3]
    assert np.allclose(parse_pose(T.ravel()), T)
    for bad in ([1.0] * 12, [0.0] * 16, [*list(T.ravel()[:15]), 2.0], [np.inf] + [0.0] * 11):
        with pytest.raises(InvalidInput) as info:
            parse_pose(bad)
        assert info.value.field == "T_world_cam"
