"""Fixtures for trainer tests: small configs and random KITTI-like scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import alpha_from_rotation_y
from trainer.config import TrainConfig, get_config

# One thread: multi-threaded OpenMP degrades badly when the CI machine is oversubscribed.
torch.set_num_threads(1)


def small_config(**model) -> TrainConfig:
    """The tiny preset at 256×96 input (fast), with overrides of ModelConfig fields."""
    config = get_config("tiny")
    config.model = dataclasses.replace(
        config.model, input_width=256, input_height=96, focal_ref=721.5377 * 96 / 375, **model
    )
    config.threads = 1
    return config


def random_cars(rng: np.random.Generator, camera: Camera, n: int) -> list[Detection]:
    """n visible cars in front of the camera, with labels consistent with the projection."""
    cars: list[Detection] = []
    while len(cars) < n:
        z = rng.uniform(5.0, 50.0)
        x = rng.uniform(-0.4, 0.4) * z
        dims = (rng.uniform(1.3, 1.8), rng.uniform(1.5, 1.9), rng.uniform(3.2, 4.8))
        location = (x, 1.65 + rng.uniform(-0.2, 0.2), z)
        rot = rng.uniform(-np.pi, np.pi)
        corners = box_corners(np.array(dims), np.array(location), rot)[None]
        bbox, valid = project_boxes(camera, corners)
        if not valid[0] or bbox[0, 3] - bbox[0, 1] < 15:
            continue
        alpha = float(alpha_from_rotation_y(rot, x, z))
        cars.append(
            Detection(
                alpha=alpha,
                bbox=tuple(bbox[0]),
                dims=dims,
                location=location,
                rotation_y=rot,
            )
        )
    return cars


@pytest.fixture
def torch_seed():
    torch.manual_seed(0)


FIXTURE_CAMERA = Camera.from_K([400.0, 0, 320, 0, 400.0, 100, 0, 0, 1], 640, 200)


def _draw_car(image: np.ndarray, camera: Camera, car: Detection, colour) -> None:
    import cv2

    from mapping.geometry.camera import project_points

    corners = box_corners(np.array(car.dims), np.array(car.location), car.rotation_y)
    uv, _ = project_points(camera.P, corners)
    hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
    cv2.fillConvexPoly(image, hull, colour)
    center = np.array(car.location)
    # Front face (corners 0, 1, 5, 4) light, rear face (2, 3, 7, 6) red, where they face us.
    for face, face_colour in (((0, 1, 5, 4), (235, 235, 235)), ((2, 3, 7, 6), (30, 30, 200))):
        mid = corners[list(face)].mean(axis=0)
        normal = mid - np.array([center[0], mid[1], center[2]])
        if np.dot(normal, mid) < 0:  # facing the camera
            cv2.fillConvexPoly(image, uv[list(face)].astype(np.int32), face_colour)


def write_fixture_dataset(root, n_frames: int, seed: int = 0, cars_per_frame: int = 3):
    """A KITTI object layout directory of drawn scenes: grey road, sky, boxy two-tone cars."""
    import cv2

    from mapping.contracts.kitti import write_calib_file, write_object_labels

    rng = np.random.default_rng(seed)
    camera = FIXTURE_CAMERA
    for sub in ("image_2", "label_2", "calib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for frame in range(n_frames):
        image = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
        image[: camera.height // 2] = (200, 170, 120)
        image[camera.height // 2 :] = (90, 90, 90)
        image = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
        cars = random_cars(rng, camera, int(rng.integers(1, cars_per_frame + 1)))
        for car in sorted(cars, key=lambda c: -c.location[2]):
            colour = tuple(int(c) for c in rng.integers(40, 200, 3))
            _draw_car(image, camera, car, colour)
        name = f"{frame:06d}"
        cv2.imwrite(str(root / "image_2" / f"{name}.png"), image)
        write_object_labels(root / "label_2" / f"{name}.txt", cars)
        write_calib_file(root / "calib" / f"{name}.txt", {"P2": camera.P})
    return root


@pytest.fixture(scope="session")
def fixture_dataset(tmp_path_factory):
    return write_fixture_dataset(tmp_path_factory.mktemp("kitti_fixture"), 24)
