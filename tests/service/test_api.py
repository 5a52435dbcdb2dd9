"""The HTTP API against a live server: sessions, frames, labels, map, dataset, errors, access."""

from __future__ import annotations

import io
import json
import tarfile

import cv2
import httpx
import numpy as np
import pytest

from mapping.contracts.kitti import parse_object_line, read_projection
from tests.service.conftest import (
    CAMERA_JSON,
    HEIGHT,
    WIDTH,
    det_json,
    image_bytes,
    pose_forward,
    synthetic_stream,
)


def new_session(client: httpx.Client, **options) -> str:
    r = client.post("/v1/sessions", json={"name": "t", "camera": CAMERA_JSON, "options": options})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def post_frame(client, sid, index, T, image=None, detections=None, timestamp=0.0):
    meta = {"index": index, "timestamp": timestamp, "T_world_cam": np.ravel(T).tolist()}
    if detections is not None:
        meta["detections"] = detections
    files = {"image": ("i.png", image, "image/png")} if image is not None else None
    return client.post(f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(meta)}, files=files)


def error_of(r: httpx.Response) -> dict:
    body = r.json()
    assert set(body) == {"error"}, body
    return body["error"]


def test_health_needs_no_key(server):
    assert httpx.get(server.url + "/healthz").json() == {"status": "ok"}
    ready = httpx.get(server.url + "/readyz").json()
    assert ready["ready"] is True and len(ready["model_version"]) == 16


def test_requests_need_a_valid_key(server):
    r = httpx.get(server.url + "/v1/sessions")
    assert r.status_code == 401 and error_of(r)["type"] == "unauthorized"
    r = httpx.get(server.url + "/v1/sessions", headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401
    assert httpx.get(server.url + "/metrics").status_code == 401


def test_session_lifecycle(client_a):
    sid = new_session(client_a, score_threshold=0.4, frame_window=7)
    s = client_a.get(f"/v1/sessions/{sid}").json()
    assert s["status"] == "open" and s["frames"] == 0
    assert (
        s["options"]["score_threshold"] == 0.4
        and s["options"]["map"]["labels"]["frame_window"] == 7
    )
    assert s["camera"]["P"][:3] == CAMERA_JSON["K"][:3]
    assert sid in [x["id"] for x in client_a.get("/v1/sessions").json()["sessions"]]
    assert client_a.post(f"/v1/sessions/{sid}/close").json()["status"] == "closed"
    r = post_frame(client_a, sid, 0, np.eye(4), detections=[])
    assert r.status_code == 409 and error_of(r)["field"] == "session_id"
    assert client_a.delete(f"/v1/sessions/{sid}").status_code == 204
    assert client_a.get(f"/v1/sessions/{sid}").status_code == 404


def test_other_tenant_sees_404(client_a, client_b):
    sid = new_session(client_a)
    assert client_b.get(f"/v1/sessions/{sid}").status_code == 404
    assert client_b.get(f"/v1/sessions/{sid}/map").status_code == 404
    assert post_frame(client_b, sid, 0, np.eye(4), detections=[]).status_code == 404
    assert sid not in [x["id"] for x in client_b.get("/v1/sessions").json()["sessions"]]


def test_frame_with_image_runs_the_model(client_a, rng):
    sid = new_session(client_a)
    r = post_frame(client_a, sid, 0, np.eye(4), image=image_bytes(rng))
    assert r.status_code == 200, r.text
    body = r.json()
    active = client_a.get("/v1/models").json()["active"]
    assert body["source"] == "model" and body["model_version"] == active
    assert body["revision"] >= 1 and not body["replayed"]
    jpeg = image_bytes(rng, ".jpg")
    r = client_a.put(
        f"/v1/sessions/{sid}/frames/1",
        params={"T_world_cam": ",".join(map(str, pose_forward(1.0)[:3].ravel()))},
        content=jpeg,
        headers={"Content-Type": "image/jpeg"},
    )
    assert r.status_code == 200, r.text
    info = client_a.get(f"/v1/sessions/{sid}/frames/1").json()
    assert info["has_image"] and info["model_version"] == active
    assert np.allclose(np.reshape(info["T_world_cam"], (4, 4)), pose_forward(1.0))


def test_precomputed_stream_gives_labels_json_kitti_map(client_a, camera):
    stream = synthetic_stream(camera, 12)
    sid = new_session(client_a)
    revisions = []
    for k in range(12):
        dets = [det_json(d) for d in stream.detections[k]]
        r = post_frame(client_a, sid, k, stream.poses[k], detections=dets, timestamp=0.1 * k)
        assert r.status_code == 200, r.text
        assert r.json()["source"] == "precomputed" and r.json()["model_version"] is None
        revisions.append(r.json()["revision"])
    assert revisions == sorted(revisions) and len(set(revisions)) == 12
    r = client_a.get(f"/v1/sessions/{sid}/frames/6/labels")
    labels = r.json()
    assert int(r.headers["X-Map-Revision"]) == labels["revision"] == revisions[-1]
    assert len(labels["labels"]) >= 1

    # Every car the map knows in view is labelled, those the stream's detector no longer sees
    # (cut by the image border beside the camera) too; KITTI hard leaves those out.
    def devkit(x: dict, height: float, occluded: int, truncated: float) -> bool:
        return (
            x["bbox"][3] - x["bbox"][1] >= height
            and x["occluded"] <= occluded
            and (x["truncated"] <= truncated)
        )

    for level, limits in {"moderate": (25, 1, 0.3), "hard": (25, 2, 0.5)}.items():
        r = client_a.get(f"/v1/sessions/{sid}/frames/6/labels", params={"difficulty": level})
        assert r.status_code == 200
        assert r.json()["labels"] == [x for x in labels["labels"] if devkit(x, *limits)]
    bad = client_a.get(f"/v1/sessions/{sid}/frames/6/labels", params={"difficulty": "extreme"})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "difficulty"
    cut = [x for x in labels["labels"] if x["truncated"] > 0.5]
    assert cut and all(x["bbox"][0] >= 0 and x["bbox"][2] <= WIDTH - 1 for x in cut)
    # every label the border does not cut is one of the ground-truth cars of that frame
    # (precomputed = exact GT)
    gt = np.array([d.location for d in stream.detections[6]])
    for label in [x for x in labels["labels"] if x["truncated"] <= 0.5]:
        assert np.min(np.linalg.norm(gt - np.array(label["location"]), axis=1)) < 0.05
        assert label["track_id"] is not None and label["extra"]["revision"] == labels["revision"]
    text = client_a.get(f"/v1/sessions/{sid}/frames/6/labels", params={"format": "kitti"}).text
    parsed = [parse_object_line(line) for line in text.splitlines()]
    assert len(parsed) == len(labels["labels"])
    assert np.allclose(
        [p.location for p in parsed], [x["location"] for x in labels["labels"]], atol=1e-5
    )
    landmarks = client_a.get(f"/v1/sessions/{sid}/map").json()
    assert landmarks["revision"] == revisions[-1] and len(landmarks["landmarks"]) >= 1


def test_fleet_detections_that_score_lower_still_label_over_http(client_a, camera):
    """The same stream at 0.6× its scores (0.54, below confirm_score 0.7 and passthrough 0.8):
    the session's map scales its thresholds to the drive and labels the same cars, saying so
    in each label; with the calibration turned off in the session's map options, it labels
    none once they are established."""
    stream = synthetic_stream(camera, 12)
    sids = {"plain": new_session(client_a), "low": new_session(client_a),
            "off": new_session(client_a, map={"calibration": {"score_scale_landmarks": 0}})}  # fmt: skip
    for k in range(12):
        for name, sid in sids.items():
            factor = 1.0 if name == "plain" else 0.6
            dets = [{**det_json(d), "score": factor * d.score} for d in stream.detections[k]]
            assert post_frame(client_a, sid, k, stream.poses[k], detections=dets).status_code == 200
    labels = {name: client_a.get(f"/v1/sessions/{sid}/frames/6/labels").json()["labels"]
              for name, sid in sids.items()}  # fmt: skip
    assert len(labels["plain"]) >= 1 and labels["off"] == []

    # The cars in view (those the border cuts past the detections' reach aside, where the
    # labels lean on the young landmarks' own scores)
    def inside(found: list[dict]) -> list[list[float]]:
        return [x["location"] for x in found if x["truncated"] <= 0.5]

    assert np.allclose(inside(labels["low"]), inside(labels["plain"]), atol=1e-9)
    assert all(x["extra"]["score_scale"] == 1.0 for x in labels["plain"])
    assert all(x["extra"]["score_scale"] < 1.0 for x in labels["low"])


def test_existence_labels_are_deferred_to_when_they_are_asked(client_a, camera):
    """With existence.enabled a frame's answer carries no labels (they re-collect the whole
    session's evidence at every revision); asked for, they are those of the final map, and
    a default session's frames still answer with theirs."""
    stream = synthetic_stream(camera, 12)
    sid = new_session(client_a, map={"existence": {"enabled": True}})
    plain = new_session(client_a)
    for k in range(12):
        dets = [det_json(d) for d in stream.detections[k]]
        answer = post_frame(client_a, sid, k, stream.poses[k], detections=dets).json()
        assert answer["labels_deferred"] is True and answer["labels"] == []
        other = post_frame(client_a, plain, k, stream.poses[k], detections=dets).json()
        assert other["labels_deferred"] is False
    assert len(other["labels"]) >= 1
    replay = post_frame(client_a, sid, 11, stream.poses[11], detections=dets).json()
    assert replay["replayed"] and replay["labels_deferred"] and replay["labels"] == []
    assert replay["revision"] == answer["revision"]
    labels = client_a.get(f"/v1/sessions/{sid}/frames/11/labels").json()
    assert labels["revision"] == answer["revision"] and len(labels["labels"]) >= 1
    gt = np.array([d.location for d in stream.detections[11]])
    for label in labels["labels"]:
        assert np.min(np.linalg.norm(gt - np.array(label["location"]), axis=1)) < 0.05


def test_retry_is_idempotent_and_conflicting_rewrite_is_409(client_a, camera):
    stream = synthetic_stream(camera, 3)
    sid = new_session(client_a)
    dets = [det_json(d) for d in stream.detections[0]]
    first = post_frame(client_a, sid, 0, stream.poses[0], detections=dets).json()
    again = post_frame(client_a, sid, 0, stream.poses[0], detections=dets).json()
    assert again["replayed"] and again["revision"] == first["revision"]
    assert again["detections"] == first["detections"]
    assert client_a.get(f"/v1/sessions/{sid}").json()["frames"] == 1
    r = post_frame(client_a, sid, 0, stream.poses[1], detections=dets)
    assert r.status_code == 409 and error_of(r)["field"] == "index"


def test_out_of_order_frames(client_a, camera):
    stream = synthetic_stream(camera, 8)
    sid = new_session(client_a)
    for k in [5, 1, 7, 0, 3, 2, 6, 4]:
        dets = [det_json(d) for d in stream.detections[k]]
        assert post_frame(client_a, sid, k, stream.poses[k], detections=dets).status_code == 200
    assert client_a.get(f"/v1/sessions/{sid}/frames").json()["indices"] == list(range(8))


@pytest.mark.parametrize(
    ("meta_change", "field"),
    [
        ({"T_world_cam": [float("nan")] + [0.0] * 11}, "meta.T_world_cam.0"),
        ({"T_world_cam": [2.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}, "T_world_cam"),
        ({"T_world_cam": [1.0] * 13}, "T_world_cam"),
        ({"index": -1}, "meta.index"),
        ({"detections": [{"alpha": 0, "bbox": [0, 0, 1], "dims": [1, 1, 1],
                          "location": [0, 0, 5], "rotation_y": 0}]}, "meta.detections.0.bbox"),
        ({"detections": [{"alpha": 0, "bbox": [0, 0, 1, 1], "dims": [1, 1, 1],
                          "location": [0, 0, float("inf")], "rotation_y": 0}]},
         "meta.detections.0.location.2"),
    ],
)  # fmt: skip
def test_bad_frame_metadata_is_422_naming_the_field(client_a, meta_change, field):
    sid = new_session(client_a)
    meta = {"index": 0, "T_world_cam": np.eye(4).ravel().tolist(), "detections": []}
    meta.update(meta_change)
    r = client_a.post(f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(meta)})
    assert r.status_code == 422, r.text
    assert error_of(r)["field"] == field


def test_bad_images_are_422(client_a, rng):
    sid = new_session(client_a)
    png = image_bytes(rng)
    jpeg = image_bytes(rng, ".jpg")
    cases = {
        "truncated PNG": png[: len(png) // 2],
        "truncated JPEG": jpeg[: len(jpeg) - 100],
        "not an image": b"hello world" * 10,
        "wrong size": image_bytes(rng, size=(WIDTH // 2, HEIGHT)),
    }
    for why, data in cases.items():
        r = post_frame(client_a, sid, 0, np.eye(4), image=data)
        assert r.status_code == 422, (why, r.text)
        assert error_of(r)["field"] == "image", why
    r = post_frame(client_a, sid, 0, np.eye(4))  # neither image nor detections
    assert r.status_code == 422 and error_of(r)["field"] == "image"
    assert client_a.get(f"/v1/sessions/{sid}").json()["frames"] == 0


def test_a_second_image_or_meta_part_is_422_not_ignored(client_a, rng):
    sid = new_session(client_a)
    meta = json.dumps({"index": 0, "T_world_cam": np.eye(4).ravel().tolist()})
    png = ("f.png", image_bytes(rng), "image/png")
    r = client_a.post(
        f"/v1/sessions/{sid}/frames", data={"meta": meta}, files=[("image", png), ("image", png)]
    )
    assert r.status_code == 422 and error_of(r)["field"] == "image", r.text
    r = client_a.post(
        f"/v1/sessions/{sid}/frames", files=[("meta", (None, meta)), ("meta", (None, meta))]
    )
    assert r.status_code == 422 and error_of(r)["field"] == "meta", r.text
    assert client_a.get(f"/v1/sessions/{sid}").json()["frames"] == 0
    assert post_frame(client_a, sid, 0, np.eye(4), image=png[1]).status_code == 200


def test_unknown_session_and_frame_are_404(client_a):
    assert client_a.get("/v1/sessions/nope").status_code == 404
    sid = new_session(client_a)
    r = client_a.get(f"/v1/sessions/{sid}/frames/3/labels")
    assert r.status_code == 404 and error_of(r)["field"] == "index"
    assert client_a.get(f"/v1/sessions/{sid}/frames/3/preview").status_code == 404


def test_bad_session_requests_are_422(client_a):
    cases = [
        ({"camera": {"K": K_bad(), "width": 10, "height": 10}}, "camera.K"),
        ({"camera": {"P": [1.0] * 11, "width": 10, "height": 10}}, "camera.P"),
        ({"camera": {"width": 10, "height": 10}}, "camera"),
        ({"camera": dict(CAMERA_JSON, width=0)}, "camera.width"),
        (
            {"camera": CAMERA_JSON, "options": {"map": {"no_such_field": 1}}},
            "options.map.no_such_field",
        ),
        ({"camera": CAMERA_JSON, "options": {"score_threshold": 2}}, "options.score_threshold"),
        # Strict types, as the map's options: true is no threshold (it was read as 1.0 and
        # dropped every detection), a string is no number, 7.0 is no count.
        ({"camera": CAMERA_JSON, "options": {"score_threshold": True}}, "options.score_threshold"),
        ({"camera": CAMERA_JSON, "options": {"nms_iou": "0.5"}}, "options.nms_iou"),
        ({"camera": CAMERA_JSON, "options": {"frame_window": 7.0}}, "options.frame_window"),
    ]
    for body, field in cases:
        r = client_a.post("/v1/sessions", json=body)
        assert r.status_code == 422, (body, r.text)
        assert error_of(r)["field"] == field, (body, r.json())


def K_bad() -> list[float]:
    return [0.0, 0, 5, 0, 0.0, 5, 0, 0, 1]


def test_oversized_bodies_are_413(client_a):
    sid = new_session(client_a)
    big = b"\xff\xd8\xff" + b"\0" * (33 * 2**20)  # over the default 32 MiB frame limit
    r = client_a.put(
        f"/v1/sessions/{sid}/frames/0", params={"T_world_cam": "1,0,0,0,0,1,0,0,0,0,1,0"},
        content=big,
    )  # fmt: skip
    assert r.status_code == 413 and error_of(r)["type"] == "too_large"

    def chunks():  # no Content-Length: counted while streaming
        for _ in range(40):
            yield b"\0" * 2**20

    r = client_a.put(
        f"/v1/sessions/{sid}/frames/0", params={"T_world_cam": "1,0,0,0,0,1,0,0,0,0,1,0"},
        content=chunks(),
    )  # fmt: skip
    assert r.status_code == 413
    assert client_a.get(f"/v1/sessions/{sid}").json()["frames"] == 0


def test_dataset_archive_is_kitti_object_layout(client_a, camera, rng, tmp_path):
    stream = synthetic_stream(camera, 10)
    sid = new_session(client_a)
    for k in range(10):
        dets = [det_json(d) for d in stream.detections[k]]
        image = image_bytes(rng) if k != 4 else None
        assert post_frame(client_a, sid, k, stream.poses[k], image, dets).status_code == 200
    r = client_a.get(f"/v1/sessions/{sid}/dataset")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-tar"
    assert "content-length" not in r.headers  # streamed
    with tarfile.open(fileobj=io.BytesIO(r.content)) as tar:
        names = set(tar.getnames())
        manifest = json.loads(tar.extractfile("manifest.json").read())
        label_6 = tar.extractfile("label_2/000006.txt").read().decode()
        calib = tar.extractfile("calib/000006.txt").read()
        image = tar.extractfile("image_2/000006.png").read()
    expected = {f"{d}/{k:06d}.{e}" for k in range(10) if k != 4
                for d, e in (("image_2", "png"), ("label_2", "txt"), ("calib", "txt"))}  # fmt: skip
    assert names == expected | {"manifest.json"}
    assert manifest["frames"] == [k for k in range(10) if k != 4]
    assert manifest["frames_without_image"] == [4]
    assert manifest["revision"] == int(r.headers["X-Map-Revision"])
    kitti = client_a.get(f"/v1/sessions/{sid}/frames/6/labels", params={"format": "kitti"}).text
    assert label_6 == kitti
    assert cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR).shape == (
        HEIGHT,
        WIDTH,
        3,
    )
    (tmp_path / "calib.txt").write_bytes(calib)
    assert np.allclose(read_projection(tmp_path / "calib.txt"), camera.P)
    assert manifest["difficulty"] == "all"
    r = client_a.get(f"/v1/sessions/{sid}/dataset", params={"difficulty": "easy"})
    with tarfile.open(fileobj=io.BytesIO(r.content)) as tar:
        easy = json.loads(tar.extractfile("manifest.json").read())
        easy_6 = tar.extractfile("label_2/000006.txt").read().decode()
    wanted = client_a.get(f"/v1/sessions/{sid}/frames/6/labels",
                          params={"format": "kitti", "difficulty": "easy"}).text  # fmt: skip
    assert easy["difficulty"] == "easy" and easy_6 == wanted
    assert set(easy_6.splitlines()) <= set(label_6.splitlines())


def test_preview_is_a_png_with_boxes_drawn(client_a, camera, rng):
    stream = synthetic_stream(camera, 8)
    sid = new_session(client_a)
    blank = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    png = cv2.imencode(".png", blank)[1].tobytes()
    for k in range(8):
        dets = [det_json(d) for d in stream.detections[k]]
        assert post_frame(client_a, sid, k, stream.poses[k], png, dets).status_code == 200
    r = client_a.get(f"/v1/sessions/{sid}/frames/5/preview")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    drawn = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert drawn.shape == blank.shape
    assert (np.abs(drawn.astype(int) - 128).sum(axis=2) > 60).sum() > 50  # boxes are there


def test_metrics_count_frames_and_errors(client_a, camera):
    sid = new_session(client_a)
    post_frame(client_a, sid, 0, np.eye(4), detections=[])
    post_frame(client_a, sid, 1, np.eye(4) * 2, detections=[])
    text = client_a.get("/metrics").text
    assert 'selfsup3d_frames_total{outcome="committed",source="precomputed"}' in text
    assert "selfsup3d_frame_stage_seconds_bucket" in text
    assert "selfsup3d_inference_queue_depth" in text
    assert 'selfsup3d_errors_total{kind="422"}' in text
    assert 'route="/v1/sessions/{session_id}/frames"' in text


def test_the_service_and_the_command_lines_offer_the_same_levels():
    from typing import get_args

    from mapping.labels.difficulty import DIFFICULTIES
    from service.api.deps import DifficultyQuery

    literal, _query = get_args(DifficultyQuery)
    assert get_args(literal) == tuple(DIFFICULTIES)
