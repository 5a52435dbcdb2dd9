"""trainer.data: loading, flip geometry, augmentation consistency, mixing, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mapping.contracts.decoding import decode_grid
from mapping.contracts.detections import UNKNOWN_ALPHA
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.camera import project_points
from trainer.coder import targets_to_raw
from trainer.config import DataConfig
from trainer.data import (
    DatasetError,
    KittiObjectDataset,
    MixedDataset,
    MixedSampler,
    collate,
    data_fingerprint,
    kmeans_anchors,
    mirror_camera,
    mirror_labels,
)

from .conftest import FIXTURE_CAMERA, random_cars, small_config, write_fixture_dataset


def test_mirror_is_the_flipped_image(kitti_camera):
    """Mirrored labels through the mirrored camera land at u → W − u of the original."""
    cars = random_cars(np.random.default_rng(3), kitti_camera, 5)
    mirrored, cam_m = mirror_labels(cars, kitti_camera.width), mirror_camera(kitti_camera)
    for car, m in zip(cars, mirrored, strict=True):
        c = box_corners(np.array(car.dims), np.array(car.location), car.rotation_y)
        cm = box_corners(np.array(m.dims), np.array(m.location), m.rotation_y)
        uv, _ = project_points(kitti_camera.P, c)
        uv_m, _ = project_points(cam_m.P, cm)
        # Same corner set, mirrored in the image (corner order changes with the mirror).
        got = np.sort(uv_m[:, 0])
        np.testing.assert_allclose(got, np.sort(kitti_camera.width - uv[:, 0]), atol=1e-6)
        np.testing.assert_allclose(np.sort(uv_m[:, 1]), np.sort(uv[:, 1]), atol=1e-6)
        # alpha and rotation_y stay consistent: alpha = rotation_y − atan2(x, z).
        expect = np.arctan2(np.sin(m.rotation_y - np.arctan2(m.location[0], m.location[2])),
                            np.cos(m.rotation_y - np.arctan2(m.location[0], m.location[2])))  # fmt: skip
        assert m.alpha == pytest.approx(float(expect), abs=1e-9)
        box_m, _ = project_boxes(cam_m, cm[None], clip=False)
        box, _ = project_boxes(kitti_camera, c[None], clip=False)
        np.testing.assert_allclose(box_m[0, [0, 2]], kitti_camera.width - box[0, [2, 0]], atol=1e-6)
    # An unknown heading stays unknown (mirroring −10 would make it a real angle).
    unknown = mirror_labels([cars[0].with_(alpha=UNKNOWN_ALPHA)], kitti_camera.width)[0]
    assert unknown.alpha == UNKNOWN_ALPHA and unknown.rotation_y == mirrored[0].rotation_y


def _sample(ds, index, **aug):
    ds.config = dataclasses.replace(ds.config, **aug)
    return ds.training_sample(index, np.random.default_rng(0))


def test_flip_targets_match_the_flipped_image(fixture_dataset):
    spec = small_config().model.spec()
    ds = KittiObjectDataset(fixture_dataset, spec, DataConfig(), train=True)
    plain = _sample(ds, 0, flip_prob=0.0, scale_jitter=0.0, photometric=False)
    flipped = _sample(ds, 0, flip_prob=1.0, scale_jitter=0.0, photometric=False)
    np.testing.assert_array_equal(flipped["image"].numpy(), plain["image"].numpy()[:, :, ::-1])
    g0 = decode_grid(targets_to_raw(plain["targets"], spec).numpy(), spec)
    g1 = decode_grid(targets_to_raw(flipped["targets"], spec).numpy(), spec)
    sel0, sel1 = g0["score"] > 0.5, g1["score"] > 0.5
    assert sel0.sum() == sel1.sum() > 0
    c0 = g0["center"][sel0][np.argsort(g0["z_norm"][sel0])]
    c1 = g1["center"][sel1][np.argsort(g1["z_norm"][sel1])]
    np.testing.assert_allclose(c1[:, 0], spec.input_width - c0[:, 0], atol=1e-3)
    np.testing.assert_allclose(c1[:, 1], c0[:, 1], atol=1e-3)
    a0 = g0["alpha"][sel0][np.argsort(g0["z_norm"][sel0])]
    a1 = g1["alpha"][sel1][np.argsort(g1["z_norm"][sel1])]
    np.testing.assert_allclose(np.cos(a1), -np.cos(a0), atol=1e-5)  # α → π − α
    np.testing.assert_allclose(np.sin(a1), np.sin(a0), atol=1e-5)


def test_zoom_scales_normalised_depth(fixture_dataset):
    """Zooming the image by z makes objects look 1/z as far (the focal normalisation)."""
    spec = small_config().model.spec()
    ds = KittiObjectDataset(fixture_dataset, spec, DataConfig(), train=True)
    plain = _sample(ds, 1, flip_prob=0.0, scale_jitter=0.0, photometric=False)
    ds.config = dataclasses.replace(ds.config, scale_jitter=0.3)
    zoomed = ds.training_sample(1, np.random.default_rng(0))
    z0 = decode_grid(targets_to_raw(plain["targets"], spec).numpy(), spec)
    z1 = decode_grid(targets_to_raw(zoomed["targets"], spec).numpy(), spec)
    d0 = np.sort(z0["z_norm"][z0["score"] > 0.5])
    d1 = np.sort(z1["z_norm"][z1["score"] > 0.5])
    assert len(d0) == len(d1) >= 2  # this frame's cars stay in view
    ratio = d0 / d1  # one common zoom factor for every object
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-5)
    assert 0.7 <= ratio[0] <= 1.3 and abs(ratio[0] - 1) > 1e-3


def test_eval_items_and_collate(fixture_dataset):
    spec = small_config().model.spec()
    ds = KittiObjectDataset(fixture_dataset, spec, train=False)
    item = ds[0]
    assert item["image"].shape == (3, spec.input_height, spec.input_width)
    assert item["frame"].camera.width == FIXTURE_CAMERA.width
    train = KittiObjectDataset(fixture_dataset, spec, train=True)
    batch = collate([train[(0, 1)], train[(1, 2)]])
    assert batch["image"].shape == (2, 3, spec.input_height, spec.input_width)
    assert batch["targets"]["pos"].shape == (2, *spec.grid, spec.num_anchors)
    assert batch["targets"]["gt_boxes"].shape[0] == 2


def test_complete_frame_ids_give_background_loss_to_those_frames_only(tmp_path):
    root = write_fixture_dataset(tmp_path, 4)
    spec = small_config().model.spec()

    def negatives(complete) -> list[bool]:
        ds = KittiObjectDataset(root, spec, complete=complete)
        return [bool(ds[(i, 0)]["targets"]["negatives"]) for i in range(len(ds))]

    assert [f.frame_id for f in KittiObjectDataset(root, spec).frames] == [
        "000000",
        "000001",
        "000002",
        "000003",
    ]
    assert negatives({"000001", "000003", "000099"}) == [False, True, False, True]
    assert negatives([]) == negatives(False) == [False] * 4
    assert negatives(True) == [True] * 4
    with pytest.raises(TypeError, match="complete"):
        KittiObjectDataset(root, spec, complete="000001")


def test_mixed_sampler_weights_and_determinism():
    sampler = MixedSampler([10, 100], [3.0, 1.0], num_samples=400, seed=5)
    drawn = [i for i, _ in sampler]
    assert len(drawn) == 400
    assert sum(i < 10 for i in drawn) == 300  # 3:1 even though the first set is 10× smaller
    again = [i for i, _ in MixedSampler([10, 100], [3.0, 1.0], 400, seed=5)]
    assert drawn == again
    sampler.set_epoch(1)
    assert [i for i, _ in sampler] != drawn
    # One dataset, default size: a permutation (every image once per epoch).
    assert sorted(i for i, _ in MixedSampler([7], [1.0], None, seed=0)) == list(range(7))
    with pytest.raises(ValueError, match="weights"):
        MixedSampler([1, 2], [1.0], None, 0)


def test_mixed_dataset_routes_indices(fixture_dataset):
    spec = small_config().model.spec()
    a = KittiObjectDataset(fixture_dataset, spec, frames=["000000", "000001"])
    b = KittiObjectDataset(fixture_dataset, spec, frames=["000005"])
    mixed = MixedDataset([a, b])
    assert len(mixed) == 3
    torch.testing.assert_close(mixed[(2, 7)]["image"], b[(0, 7)]["image"])


def test_kmeans_anchors_and_fingerprint(fixture_dataset):
    spec = small_config().model.spec()
    ds = KittiObjectDataset(fixture_dataset, spec)
    anchors = kmeans_anchors([ds], 4)
    assert len(anchors) == 4 and list(anchors) == sorted(anchors)
    assert 3.0 < anchors[0] and anchors[-1] < 60.0
    assert data_fingerprint([fixture_dataset]) == data_fingerprint([fixture_dataset])


def test_bad_directories_name_the_file(tmp_path, fixture_dataset):
    spec = small_config().model.spec()
    with pytest.raises(DatasetError, match="image_2"):
        KittiObjectDataset(tmp_path, spec)
    broken = tmp_path / "broken"
    for sub in ("image_2", "label_2", "calib"):
        (broken / sub).mkdir(parents=True)
    (broken / "image_2" / "000000.png").write_bytes(
        (fixture_dataset / "image_2" / "000000.png").read_bytes()
    )
    with pytest.raises(DatasetError, match=r"label_2/000000\.txt"):
        KittiObjectDataset(broken, spec)
    (broken / "label_2" / "000000.txt").write_text("Car 0 0 oops\n")
    (broken / "calib" / "000000.txt").write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"000000\.txt"):
        KittiObjectDataset(broken, spec)


def _photometric_reference(image, rng):
    """The jitter written out step by step in float (no noise)."""
    x = image.astype(np.float64)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.4)
    x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean()
    x = x * rng.uniform(0.65, 1.35) * rng.uniform(0.9, 1.1, size=3)
    return np.clip(x, 0, 255), rng.uniform() < 0.5


def test_photometric_is_the_stepwise_jitter_in_one_transform():
    from trainer.data import _photometric

    image = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    checked = 0
    for seed in range(20):
        expected, noisy = _photometric_reference(image, np.random.default_rng(seed))
        out = _photometric(image, np.random.default_rng(seed))
        assert out.dtype == np.uint8 and out.shape == image.shape
        if noisy:  # the same colour jitter plus zero-mean noise of σ ≤ 6 grey levels
            assert abs(float(out.astype(float).mean() - expected.mean())) < 1.5
        else:
            np.testing.assert_allclose(out, expected, atol=1.0)
            checked += 1
    assert checked >= 5
    again = _photometric(image, np.random.default_rng(3))
    assert np.array_equal(again, _photometric(image, np.random.default_rng(3)))  # seeded
