"""trainer.finetune: a pulled dataset's reviewed frames train with complete labels."""

from __future__ import annotations

import json

import pytest

from trainer.data import KittiObjectDataset
from trainer.finetune import label_sources, reviewed_frames

from .conftest import small_config, write_fixture_dataset


def _pulled(root, **manifest):
    write_fixture_dataset(root, 4)
    base = {"session_id": "s", "revision": 3, "frames": [0, 1, 2, 3]}
    (root / "manifest.json").write_text(json.dumps({**base, **manifest}))
    return root


def test_reviewed_frames_are_the_manifests_indices_as_file_stems(tmp_path):
    assert reviewed_frames(tmp_path) == frozenset()  # no manifest
    old = _pulled(tmp_path / "old")  # a service from before reviews
    assert reviewed_frames(old) == frozenset()
    new = _pulled(tmp_path / "new", reviewed_frames=[2, 0, 12])
    assert reviewed_frames(new) == {"000000", "000002", "000012"}
    (new / "manifest.json").write_text(json.dumps({"reviewed_frames": ["2"]}))
    with pytest.raises(ValueError, match="reviewed_frames"):
        reviewed_frames(new)


def test_pulled_labels_are_complete_on_reviewed_frames_only(tmp_path):
    reviewed = _pulled(tmp_path / "reviewed", reviewed_frames=[1, 2])
    unreviewed = _pulled(tmp_path / "unreviewed", reviewed_frames=[])
    old = _pulled(tmp_path / "old")
    sources = label_sources([reviewed, unreviewed, old], 0.5)
    assert [s.weight for s in sources] == [0.5] * 3
    assert sources[0].complete == {"000001", "000002"}
    assert sources[1].complete is False and sources[2].complete is False  # as before reviews
    assert all(s.complete is True for s in label_sources([reviewed, old], 1.0, True))
    spec = small_config().model.spec()
    ds = KittiObjectDataset(sources[0].root, spec, complete=sources[0].complete)
    negatives = [bool(ds[(i, 0)]["targets"]["negatives"]) for i in range(len(ds))]
    assert negatives == [False, True, True, False]
