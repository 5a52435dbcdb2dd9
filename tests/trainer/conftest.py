"""Fixtures for trainer tests: small configs and random KITTI-like scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mapping.detections import Detection
from mapping.geometry import Camera, alpha_from_rotation_y, box_corners, project_boxes
from trainer.config import TrainConfig, get_config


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
