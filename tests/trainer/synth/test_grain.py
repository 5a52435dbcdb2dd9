"""Coarse sensor grain: only where a domain has it, and the same after downscaling."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np

from trainer.synth import kitti_camera
from trainer.synth.domains import get_domain
from trainer.synth.render import _postprocess
from trainer.synth.street import _sample_lighting
from trainer.synth.world import Lighting


def _lighting(grain: float) -> Lighting:
    grey = np.full(3, 128.0)
    return Lighting(
        sun=np.array([0.0, -1.0, 0.0]),
        sun_strength=0.5,
        ambient=0.5,
        exposure=1.0,
        tint=np.ones(3),
        sky_zenith=grey,
        sky_horizon=grey,
        haze_distance=300.0,
        noise_sigma=0.0,
        blur_sigma=0.0,
        grain_sigma=grain,
    )


def test_grain_is_drawn_only_where_the_domain_has_it():
    # Source draws exactly what it drew before grain existed: the stream after is the same.
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    assert _sample_lighting(a, get_domain("source")).grain_sigma == 0.0
    b.uniform(size=5)  # sun elevation, azimuth, strength, ambient, exposure
    b.uniform(size=(2, 3))  # sky colour jitters
    b.uniform(size=3)  # haze, noise, blur
    assert a.bit_generator.state == b.bit_generator.state
    target = _sample_lighting(np.random.default_rng(3), get_domain("target"))
    lo, hi = get_domain("target").grain_sigma
    assert lo <= target.grain_sigma <= hi and hi > 0


def test_grain_survives_the_networks_downscale():
    """Rendered at KITTI's 1242×375 and resized to 636×192 (what the network sees), the grain
    keeps most of its strength; per-pixel noise of the same σ loses about half."""
    flat = np.full((375, 1242, 3), 128, np.uint8)
    full = kitti_camera()
    world = SimpleNamespace(lighting=_lighting(12.0))
    grained = _postprocess(flat.copy(), world, full, np.random.default_rng(0))
    small = cv2.resize(grained, (636, 192), interpolation=cv2.INTER_AREA).astype(float)
    rendered_small = _postprocess(
        np.full((192, 636, 3), 128, np.uint8),
        world,
        kitti_camera().scaled(0.512),
        np.random.default_rng(0),
    ).astype(float)
    assert abs(grained.astype(float).std() - 12.0) < 1.0
    assert abs(rendered_small.std() - 12.0) < 1.0
    assert small.std() > 0.62 * 12.0
    pixel = np.random.default_rng(1).normal(0, 12.0, flat.shape) + 128
    assert cv2.resize(pixel, (636, 192), interpolation=cv2.INTER_AREA).std() < 0.56 * 12.0
    # No grain: the image is untouched.
    none = _postprocess(flat.copy(), SimpleNamespace(lighting=_lighting(0.0)), full, None)
    assert np.array_equal(none, flat)
