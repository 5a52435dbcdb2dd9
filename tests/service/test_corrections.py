"""Corrections over real HTTP: each op changes the labels of every frame it should, a 409 names
the correction a reviewer did not see, undo restores the map's labels, corrections are durable
across a restart and hold through new frames and a re-run, and two replicas on PostgreSQL
share them."""

from __future__ import annotations

import json
import tarfile
from io import BytesIO

import httpx
import numpy as np
import pytest

from mapping.review.corrections import HUMAN_ID_BASE, CameraBox
from service.client import Client
from tests.service.conftest import ServerProcess, synthetic_stream
from tests.service.test_api import error_of, new_session
from tests.service.test_batches import meta_of, post_batch

N = 24
KEY = "key-a"


@pytest.fixture(scope="module")
def stream(camera):
    return synthetic_stream(camera, N, seed=3)


def drive(client, stream, frames=range(N)) -> str:
    sid = new_session(client)
    metas = [meta_of(k, stream.poses[k], stream.detections[k]) for k in frames]
    assert post_batch(client, sid, metas).status_code == 200
    return sid


def all_labels(client, sid) -> dict[int, list[dict]]:
    r = client.get(f"/v1/sessions/{sid}/labels")
    assert r.status_code == 200, r.text
    return {f["index"]: f["labels"] for f in r.json()["frames"]}


def tracks(labels: dict[int, list[dict]]) -> dict[int, dict[int, dict]]:
    out: dict[int, dict[int, dict]] = {}
    for k, frame in labels.items():
        for d in frame:
            out.setdefault(d["track_id"], {})[k] = d
    return out


def version(client, sid) -> int:
    return client.get(f"/v1/sessions/{sid}/labels").json()["version"]


def correct(client, sid, op, reviewer="ana", revision=None, **fields):
    body = {"op": op, "reviewer": reviewer, **fields}
    body["revision"] = version(client, sid) if revision is None else revision
    return client.post(f"/v1/sessions/{sid}/corrections", json=body)


def world(label, T) -> np.ndarray:
    box = CameraBox(tuple(label["dims"]), tuple(label["location"]), label["rotation_y"])
    return box.to_world(T).location


def test_set_box_moves_a_parked_car_in_every_frame_and_undo_restores_it(client_a, stream):
    sid = drive(client_a, stream)
    before = all_labels(client_a, sid)
    lid, seen = max(tracks(before).items(), key=lambda kv: len(kv[1]))
    k = sorted(seen)[len(seen) // 2]
    d = seen[k]
    moved = [d["location"][0] + 0.8, d["location"][1], d["location"][2] + 0.4]
    r = correct(
        client_a,
        sid,
        "set_box",
        landmark=lid,
        frame=k,
        box={"dims": d["dims"], "location": moved, "rotation_y": d["rotation_y"]},
    )
    assert r.status_code == 201, r.text
    c = r.json()
    assert c["op"] == "set_box" and c["landmark"] == lid and c["id"] == "c000001"
    assert c["attached"] == {"landmark": lid, "status": "attached"}
    assert c["revision"] == c["seen"] + 1
    target = world({**d, "location": moved}, stream.poses[k])
    after = tracks(all_labels(client_a, sid))
    assert set(after[lid]) >= set(seen)
    for j, label in after[lid].items():
        assert label["origin"] == "human" and label["corrections"] == [c["id"]]
        assert np.allclose(world(label, stream.poses[j]), target, atol=1e-5)
    one = client_a.get(f"/v1/sessions/{sid}/frames/{k}/labels")
    assert one.headers["X-Session-Version"] == str(c["revision"])
    assert next(x for x in one.json()["labels"] if x["track_id"] == lid)["origin"] == "human"
    kitti = client_a.get(f"/v1/sessions/{sid}/frames/{k}/labels", params={"format": "kitti"})
    assert all(len(line.split()) == 16 for line in kitti.text.splitlines())
    listed = client_a.get(f"/v1/sessions/{sid}/corrections").json()
    assert [x["id"] for x in listed["corrections"]] == [c["id"]] and listed["unattached"] == []
    undo = client_a.delete(f"/v1/sessions/{sid}/corrections/{c['id']}")
    assert undo.status_code == 200 and undo.json()["undone"] is True
    restored = all_labels(client_a, sid)
    assert {k: [x["location"] for x in v] for k, v in restored.items()} == {
        k: [x["location"] for x in v] for k, v in before.items()
    }
    assert all(x["origin"] == "machine" for v in restored.values() for x in v)
    assert client_a.delete(f"/v1/sessions/{sid}/corrections/{c['id']}").status_code == 404


def test_delete_add_merge_split_and_motion(client_a, stream, camera):
    sid = drive(client_a, stream)
    cars = sorted(tracks(all_labels(client_a, sid)))
    assert correct(client_a, sid, "delete", landmark=cars[0]).status_code == 201
    assert cars[0] not in tracks(all_labels(client_a, sid))
    r = correct(
        client_a,
        sid,
        "add",
        frame=2,
        box={"dims": [1.5, 1.6, 3.9], "location": [1.0, 1.6, 14.0], "rotation_y": 0.0},
    )
    assert r.status_code == 201, r.text
    added = r.json()["landmark"]
    assert added > HUMAN_ID_BASE
    seen = tracks(all_labels(client_a, sid))[added]
    assert 2 in seen and all(x["origin"] == "human" for x in seen.values())
    a, b = cars[1], cars[2]
    assert correct(client_a, sid, "merge", landmarks=[a, b]).status_code == 201
    merged = tracks(all_labels(client_a, sid))
    assert b not in merged and a in merged
    frames_a = sorted(merged[a])
    cut = frames_a[len(frames_a) // 2]
    r = correct(client_a, sid, "split", landmark=a, frame=cut)
    assert r.status_code == 201, r.text
    later = r.json()["landmark"]
    split = tracks(all_labels(client_a, sid))
    assert all(j < cut for j in split[a]) and all(j >= cut for j in split[later])
    r = correct(client_a, sid, "set_motion", landmark=cars[3], motion="parked")
    assert r.status_code == 201
    frames_c = sorted(split[cars[3]])
    span = [frames_c[1], frames_c[-2]]
    assert correct(client_a, sid, "trim", landmark=cars[3], frames=span).status_code == 201
    trimmed = tracks(all_labels(client_a, sid))[cars[3]]
    assert sorted(trimmed) == [j for j in frames_c if span[0] <= j <= span[1]]
    hide = [span[0] + 1, span[0] + 1]
    assert correct(client_a, sid, "hide", landmark=cars[3], frames=hide).status_code == 201
    assert span[0] + 1 not in tracks(all_labels(client_a, sid))[cars[3]]
    assert correct(client_a, sid, "mark_reviewed", frames=[0, 5]).status_code == 201
    review = client_a.get(f"/v1/sessions/{sid}/review").json()
    assert review["reviewed"] == [[0, 5]] and len(review["corrections"]) == 8
    assert {c["id"] for c in review["cars"]} >= {a, later, added}
    tar = tarfile.open(fileobj=BytesIO(client_a.get(f"/v1/sessions/{sid}/dataset").content))
    manifest = json.loads(tar.extractfile("manifest.json").read())
    assert manifest["reviewed_frames"] == []  # these frames came without images: not exported


def test_bad_corrections_are_named(client_a, stream):
    sid = drive(client_a, stream, range(6))
    cases = [
        ({"op": "teleport"}, 422, "op"),
        ({"op": "delete"}, 422, "landmark"),
        ({"op": "delete", "landmark": 987654}, 404, "landmark"),
        ({"op": "set_box", "landmark": 0, "frame": 99, "box": {"dims": [1, 1, 1],
          "location": [0, 1, 5], "rotation_y": 0}}, 404, "frame"),
        ({"op": "set_box", "landmark": 0, "frame": 1, "box": {"dims": [1, 1],
          "location": [0, 1, 5], "rotation_y": 0}}, 422, "box.dims"),
        ({"op": "add", "frame": 1, "box": {"dims": [1, 1, 1], "location": [0, 1, -5],
          "rotation_y": 0}}, 422, "box.location"),
        ({"op": "merge", "landmarks": [0, 0]}, 422, "landmarks"),
        ({"op": "mark_reviewed", "frames": [5, 1]}, 422, "frames"),
        ({"op": "set_motion", "landmark": 0, "motion": "flying"}, 422, "motion"),
    ]  # fmt: skip
    for body, status, field in cases:
        r = correct(client_a, sid, **body)
        assert r.status_code == status, (body, r.text)
        assert field in (error_of(r)["field"] or ""), (body, r.json())
    r = client_a.post(f"/v1/sessions/{sid}/corrections", json={"op": "delete", "landmark": 0,
                                                               "revision": 0})  # fmt: skip
    assert r.status_code == 422 and error_of(r)["field"] == "reviewer"
    r = correct(client_a, sid, "delete", revision=10**6, landmark=0)
    assert r.status_code == 422 and error_of(r)["field"] == "revision"
    assert client_a.get(f"/v1/sessions/{sid}/corrections").json()["corrections"] == []


def test_two_reviewers_conflict_on_one_car_not_on_two(client_a, stream):
    sid = drive(client_a, stream)
    a, b = sorted(tracks(all_labels(client_a, sid)))[:2]
    seen = version(client_a, sid)
    first = correct(client_a, sid, "set_motion", reviewer="ana", revision=seen, landmark=a,
                    motion="parked")  # fmt: skip
    assert first.status_code == 201
    r = correct(client_a, sid, "delete", reviewer="ben", revision=seen, landmark=a)
    assert r.status_code == 409
    err = error_of(r)
    assert err["field"] == "revision" and err["correction"] == first.json()["id"]
    assert first.json()["id"] in err["message"]
    other = correct(client_a, sid, "delete", reviewer="ben", revision=seen, landmark=b)
    assert other.status_code == 201  # another car: no conflict


def test_corrections_hold_through_new_frames_and_a_restart(tmp_path, model_path, stream):
    server = ServerProcess(tmp_path / "data", model_path).start()
    try:
        client = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {KEY}"})
        sid = drive(client, stream, range(12))
        k = 11  # the farthest car of the last frame: still ahead in the frames to come
        d = max(all_labels(client, sid)[k], key=lambda x: x["location"][2])
        lid = d["track_id"]
        box = {"dims": d["dims"], "location": [d["location"][0] + 1.0, *d["location"][1:]],
               "rotation_y": d["rotation_y"]}  # fmt: skip
        assert correct(client, sid, "set_box", landmark=lid, frame=k, box=box).status_code == 201
        target = world({**d, **box}, stream.poses[k])
        metas = [meta_of(j, stream.poses[j], stream.detections[j]) for j in range(12, N)]
        assert post_batch(client, sid, metas).status_code == 200  # the map moves on
        server.kill9()
        server = ServerProcess(tmp_path / "data", model_path).start()
        client = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {KEY}"})
        after = tracks(all_labels(client, sid))[lid]
        assert max(after) > k  # labelled in the new frames too, where it is in view
        for j, label in after.items():
            assert label["origin"] == "human"
            assert np.allclose(world(label, stream.poses[j]), target, atol=1e-5)
        listed = Client(server.url, KEY).corrections(sid)
        assert [c["op"] for c in listed["corrections"]] == ["set_box"]
    finally:
        server.stop()


def test_a_frame_answer_and_a_rerun_keep_the_corrections(server, client_a, stream):
    sid = drive(client_a, stream, range(12))
    k = 11
    d = max(all_labels(client_a, sid)[k], key=lambda x: x["location"][2])
    box = {"dims": d["dims"], "location": [d["location"][0] - 0.7, *d["location"][1:]],
           "rotation_y": d["rotation_y"]}  # fmt: skip
    c = correct(client_a, sid, "set_box", landmark=d["track_id"], frame=k, box=box).json()
    r = post_batch(client_a, sid, [meta_of(12, stream.poses[12], stream.detections[12])])
    answer = r.json()["frames"][0]["labels"]
    mine = [x for x in answer if x["track_id"] == d["track_id"]]
    assert mine and mine[0]["origin"] == "human" and mine[0]["corrections"] == [c["id"]]
    before = all_labels(client_a, sid)
    client = Client(server.url, KEY)
    client.rerun(sid)
    client.wait(sid, timeout=120)
    listed = client.corrections(sid)
    assert listed["corrections"][0]["attached"]["status"] in ("attached", "reattached")
    after = all_labels(client_a, sid)
    assert {k: sorted(x["location"] for x in v) for k, v in after.items()} == {
        k: sorted(x["location"] for x in v) for k, v in before.items()
    }


def test_reviewed_frames_reach_the_trainer_through_the_dataset(server, client_a, stream, tmp_path):
    """Frames marked reviewed are listed in the dataset's manifest (those exported, with an
    image), and the trainer's pull reads them as complete."""
    from tests.service.conftest import image_bytes
    from trainer.finetune import pull_sessions, reviewed_frames

    sid = new_session(client_a)
    rng = np.random.default_rng(0)
    metas = [meta_of(k, stream.poses[k], stream.detections[k]) for k in range(8)]
    images = {k: image_bytes(rng) for k in range(8) if k != 5}  # frame 5 comes without one
    assert post_batch(client_a, sid, metas, images).status_code == 200
    assert correct(client_a, sid, "mark_reviewed", frames=[2, 6]).status_code == 201
    tar = tarfile.open(fileobj=BytesIO(client_a.get(f"/v1/sessions/{sid}/dataset").content))
    assert json.loads(tar.extractfile("manifest.json").read())["reviewed_frames"] == [2, 3, 4, 6]
    (folder,) = pull_sessions(Client(server.url, KEY), [sid], tmp_path)
    assert reviewed_frames(folder) == {"000002", "000003", "000004", "000006"}
