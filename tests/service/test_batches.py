"""Frames in batches (POST …/frames/batch): one commit for the batch, all frames durable or
none, a bad frame named by its index, a re-sent batch replayed, the limits named; and the
same map and labels as the frames sent one at a time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.contracts.detections import Detection
from service.client import Client, Frame, ServiceHTTPError
from tests.service.conftest import CAMERA_JSON, image_bytes, synthetic_stream
from tests.service.test_api import error_of, new_session, post_frame


def meta_of(k: int, T: np.ndarray, detections: list[Detection] | None) -> dict:
    meta = {"index": k, "timestamp": 0.1 * k, "T_world_cam": np.ravel(T).tolist()}
    if detections is not None:
        meta["detections"] = [d.as_wire() for d in detections]
    return meta


def post_batch(client, sid, metas: list[dict], images: dict[int, bytes] | None = None, **params):
    files = [("meta", (None, json.dumps({"frames": metas}), "application/json"))]
    files += [
        (f"frames[{i}].image", ("i.png", data, "image/png")) for i, data in (images or {}).items()
    ]
    params.setdefault("count", len(metas))
    return client.post(f"/v1/sessions/{sid}/frames/batch", params=params, files=files)


@pytest.fixture(scope="module")
def stream(camera):
    return synthetic_stream(camera, 12)


def _metas(stream, indices) -> list[dict]:
    return [meta_of(k, stream.poses[k], stream.detections[k]) for k in indices]


def test_batches_give_the_map_and_labels_of_single_frames(client_a, stream):
    single, batched = new_session(client_a), new_session(client_a)
    for k in range(12):
        assert post_frame(client_a, single, k, stream.poses[k],
                          detections=_metas(stream, [k])[0]["detections"]).status_code == 200  # fmt: skip
    answers = []
    for start in (0, 5, 10):
        r = post_batch(client_a, batched, _metas(stream, range(start, min(start + 5, 12))))
        assert r.status_code == 200, r.text
        answers += r.json()["frames"]
    assert [a["index"] for a in answers] == list(range(12))
    assert not any(a["replayed"] for a in answers)
    assert answers[-1]["revision"] == 12
    for k in range(12):
        a = client_a.get(f"/v1/sessions/{single}/frames/{k}/labels").json()
        b = client_a.get(f"/v1/sessions/{batched}/frames/{k}/labels").json()
        assert a["labels"] == b["labels"] and a["revision"] == b["revision"] == 12
    assert (
        client_a.get(f"/v1/sessions/{batched}/map").json()["landmarks"]
        == client_a.get(f"/v1/sessions/{single}/map").json()["landmarks"]
    )


@pytest.mark.parametrize(
    ("spoil", "field"),
    [
        (lambda m: m[2].update(T_world_cam=[1.0] * 12), "frames[2].T_world_cam"),
        (lambda m: m[1].update(T_world_cam=[float("nan")] + [0.0] * 11), "frames[1].T_world_cam.0"),
        (lambda m: m[3]["detections"][0].update(score=2.0), "frames[3].detections.0.score"),
        (lambda m: m[1].update(index=m[0]["index"]), "frames[1].index"),
        (lambda m: m[0].update(detections=[m[0]["detections"][0]] * 257), "frames[0].detections"),
    ],
)
def test_a_bad_frame_is_named_and_nothing_of_the_batch_is_committed(client_a, stream, spoil, field):
    sid = new_session(client_a)
    metas = _metas(stream, range(4))
    spoil(metas)
    r = post_batch(client_a, sid, metas)
    assert r.status_code == 422 and error_of(r)["field"] == field, r.text
    assert client_a.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []
    assert client_a.get(f"/v1/sessions/{sid}").json()["map_revision"] == 0


def test_an_image_failing_mid_batch_commits_nothing_and_the_map_goes_on(client_a, stream, rng):
    """Frame 2's JPEG is truncated: found when it is decoded, after frames 0 and 1 went
    through the map; nothing is committed, and the session goes on as if it never came."""
    sid, reference = new_session(client_a), new_session(client_a)
    good = image_bytes(rng, ".jpg")
    images = {0: good, 1: good, 2: good[: len(good) // 2]}
    r = post_batch(client_a, sid, _metas(stream, range(3)), images)
    assert r.status_code == 422 and error_of(r)["field"] == "frames[2].image", r.text
    assert client_a.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []
    for target in (sid, reference):
        assert post_batch(client_a, target, _metas(stream, range(6))).status_code == 200
    assert client_a.get(f"/v1/sessions/{sid}/map").json() == {
        **client_a.get(f"/v1/sessions/{reference}/map").json(),
        "session_id": sid,
    }


def test_a_re_sent_batch_is_replayed_and_a_different_frame_is_a_409(client_a, stream):
    sid = new_session(client_a)
    first = post_batch(client_a, sid, _metas(stream, range(4)))
    assert first.status_code == 200
    again = post_batch(client_a, sid, _metas(stream, range(4)))
    assert again.status_code == 200 and all(f["replayed"] for f in again.json()["frames"])
    assert [f["detections"] for f in again.json()["frames"]] == [
        f["detections"] for f in first.json()["frames"]
    ]
    overlap = post_batch(client_a, sid, _metas(stream, range(2, 7))).json()["frames"]
    assert [f["replayed"] for f in overlap] == [True, True, False, False, False]
    assert client_a.get(f"/v1/sessions/{sid}").json()["map_revision"] == 7
    changed = _metas(stream, [7, 3])
    changed[1]["timestamp"] = 99.0
    r = post_batch(client_a, sid, changed)
    assert r.status_code == 409 and error_of(r)["field"] == "frames[1].index"
    assert client_a.get(f"/v1/sessions/{sid}/frames").json()["indices"] == list(range(7))


def test_images_in_a_batch_are_detected_as_single_frames_are(client_a, rng):
    images = [image_bytes(rng) for _ in range(3)]
    poses = [np.eye(4) for _ in range(3)]
    for k in range(3):
        poses[k][2, 3] = float(k)
    single = new_session(client_a, score_threshold=0.0)
    expected = [post_frame(client_a, single, k, poses[k], image=images[k]).json()["detections"]
                for k in range(3)]  # fmt: skip
    batched = new_session(client_a, score_threshold=0.0)
    r = post_batch(client_a, batched, [meta_of(k, poses[k], None) for k in range(3)],
                   dict(enumerate(images)))  # fmt: skip
    assert r.status_code == 200, r.text
    assert [f["detections"] for f in r.json()["frames"]] == expected
    assert all(f["source"] == "model" for f in r.json()["frames"]) and any(expected)
    no_image = post_batch(client_a, batched, [meta_of(5, poses[0], None)])
    assert no_image.status_code == 422 and error_of(no_image)["field"] == "frames[0].image"


def test_the_limits_are_named(client_a, stream):
    sid = new_session(client_a)
    metas = _metas(stream, range(3))
    r = post_batch(client_a, sid, metas, count=65)
    assert r.status_code == 422 and error_of(r)["field"] == "count"
    r = post_batch(client_a, sid, metas, count=2)
    assert r.status_code == 422 and error_of(r)["field"] == "meta.frames"
    assert "count" in error_of(r)["message"]
    r = post_batch(client_a, sid, metas, {5: b"x"})
    assert r.status_code == 422 and error_of(r)["field"] == "frames[5].image"
    assert client_a.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []


def test_the_client_streams_frames_in_batches(server, stream):
    with Client(server.url, api_key="key-a") as client:
        sid = client.create_session(CAMERA_JSON)["id"]
        frames = [Frame(k, stream.poses[k], 0.1 * k, detections=_metas(stream, [k])[0]["detections"])
                  for k in range(12)]  # fmt: skip
        answers = list(client.stream_frames(sid, frames, batch_size=5))
        assert [a["index"] for a in answers] == list(range(12))
        assert client.session(sid)["frames"] == 12
        assert client.add_frames(sid, frames[:3])[0]["replayed"]


def test_the_client_reads_one_batch_ahead_and_stops_at_a_refused_one(server, stream):
    """stream_frames encodes the next batch while one is in flight, never more: the frames
    are read at most one batch ahead of the answers, and a refused batch (a bad frame) is
    raised before any later batch is sent."""
    read: list[int] = []

    def frames(bad: int | None):
        for k in range(12):
            read.append(k)
            dets = _metas(stream, [k])[0]["detections"]
            pose = np.full(16, np.nan) if k == bad else stream.poses[k]
            yield Frame(k, pose, 0.1 * k, detections=dets)

    with Client(server.url, api_key="key-a") as client:
        sid = client.create_session(CAMERA_JSON)["id"]
        for answer in client.stream_frames(sid, frames(None), batch_size=4):
            assert len(read) <= (answer["index"] // 4 + 2) * 4
        assert len(read) == 12
        read.clear()
        sid = client.create_session(CAMERA_JSON)["id"]
        with pytest.raises(ServiceHTTPError) as refused:
            list(client.stream_frames(sid, frames(5), batch_size=4))
        assert refused.value.status == 422 and refused.value.field == "frames[1].T_world_cam.0"
        assert client.session(sid)["frames"] == 4  # the first batch; none after the bad one
        assert len(read) <= 12
