"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapping.contracts.kitti import read_projection
from mapping.geometry.camera import Camera

DATA_DIR = Path(__file__).parent / "data"
KITTI_TRACKING = DATA_DIR / "kitti_tracking"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def kitti_tracking_dir() -> Path:
    """Sequence 0000 of the real KITTI tracking data, carried in tests/data."""
    return KITTI_TRACKING


@pytest.fixture(scope="session")
def kitti_camera() -> Camera:
    """Camera 2 of KITTI tracking sequence 0000 (1242×375)."""
    return Camera(read_projection(KITTI_TRACKING / "calib" / "0000.txt"), 1242, 375)
