"""bench/review_effort.py against a real service: the simulated reviewer brings KITTI tracking
sequence 0000 (carried in tests/data) to its target through the review API, with fewer
corrections than image-space keyframes from scratch need for the same end quality."""

from __future__ import annotations

import pytest

from bench.review_effort import load_drive, review_drive, summary
from mapping.benchmark.reviewer import OPS, Target
from service.client import Client
from trainer.service_process import ServiceProcess


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("store"), env={"OMP_NUM_THREADS": "1"}) as svc:
        with Client(svc.url, svc.api_key, timeout=120.0) as c:
            yield c


def test_the_reviewer_reaches_its_target_with_fewer_actions_than_keyframes(
    client, kitti_tracking_dir
):
    drive = load_drive(kitti_tracking_dir, "0000", "default", seed=0)
    result = review_drive(client, drive, keep=True)
    outcome = result.outcome
    scored = outcome.start[2]
    assert scored > 200 and not Target().reached(*outcome.start)  # the machine's fall short
    assert outcome.reached and outcome.stopped == "target"
    quality = result.end_quality  # scored again, from the service's own labels
    assert quality["recall"] >= 0.95 and quality["precision"] >= 0.99
    assert (quality["tp"], quality["fp"]) == outcome.end[:2]
    made = sum(sum(ops.values()) for ops in result.ours.values())
    assert 0 < made == len(outcome.corrections)
    listed = client.corrections(result.session_id)["corrections"]
    assert sorted(c["op"] for c in listed) == sorted(c.op for c in outcome.corrections)
    image = sum(result.baselines["image"]["keyframes"].values())
    world = sum(result.baselines["world"]["keyframes"].values())
    assert made < image and made <= world
    assert result.baselines["image"]["recall"] >= 0.95
    s = summary([result])
    assert s["all"]["corrections_total"] == made and set(s["all"]["corrections"]) == set(OPS)
    assert s["all"]["image"]["ratio"] == image / made
    client.delete_session(result.session_id)
