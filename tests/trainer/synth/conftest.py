"""Fixtures for the synthetic-world tests: a small camera and a few rendered frames."""

from __future__ import annotations

import pytest

from trainer.synth import kitti_camera, render_labeled_frame
from trainer.synth.scenes import frame_seed


@pytest.fixture(scope="session")
def small_camera():
    """KITTI's camera 2 scaled to 621×188 (half size)."""
    return kitti_camera(621, 188)


@pytest.fixture(scope="session")
def frames(small_camera):
    """Six labeled frames per domain (source, target), rendered once."""
    return [
        render_labeled_frame(domain, frame_seed(11, i), small_camera)
        for domain in ("source", "target")
        for i in range(6)
    ]
