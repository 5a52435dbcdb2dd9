"""Domain presets: distinct appearance, the same task, deterministic worlds."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.synth.domains import DOMAINS, get_domain
from trainer.synth.street import generate_world

APPEARANCE = (
    "sky_zenith",
    "road_colour",
    "sidewalk_colour",
    "facade_palette",
    "car_palette",
    "foliage_colour",
    "exposure",
)


def test_presets_exist_and_differ_in_appearance():
    assert {"source", "target", "heldout"} <= set(DOMAINS)
    for a, b in (("source", "target"), ("source", "heldout"), ("target", "heldout")):
        da, db = get_domain(a), get_domain(b)
        for name in APPEARANCE:
            assert getattr(da, name) != getattr(db, name), (a, b, name)
        # Camera pitch differs by at most about two degrees between domains.
        assert abs(np.mean(da.camera_pitch_deg) - np.mean(db.camera_pitch_deg)) <= 2.0


def test_unknown_domain_is_rejected():
    with pytest.raises(ValueError, match="unknown domain 'winter'"):
        get_domain("winter")
    preset = get_domain("source").with_(exposure=(1.0, 1.0))
    assert get_domain(preset) is preset


def test_world_is_deterministic_and_cars_do_not_overlap():
    from trainer.synth.world import footprints_overlap, rect_footprint

    a = generate_world(np.random.default_rng(4), get_domain("target"), 0.0, 120.0)
    b = generate_world(np.random.default_rng(4), get_domain("target"), 0.0, 120.0)
    assert [t.kind for t in a.things] == [t.kind for t in b.things]
    np.testing.assert_array_equal([t.position for t in a.things], [t.position for t in b.things])
    static = [t for t in a.things if t.motion is None]
    polys = [rect_footprint(t.position, t.yaw, t.half_extent) for t in static]
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            if np.linalg.norm(polys[i].mean(0) - polys[j].mean(0)) < 40:
                assert not footprints_overlap(polys[i], polys[j]), (static[i].kind, static[j].kind)
    kinds = {t.kind for t in a.things}
    assert {"car", "building", "tree"} <= kinds


def test_blends_interpolate_between_presets():
    source, target = get_domain("source"), get_domain("target")
    half = get_domain("target@0.5")
    assert half.name == "target@0.5"
    assert get_domain("target@1") is target and get_domain("target@0.0") is source
    for a, b, m in zip(source.road_colour, target.road_colour, half.road_colour, strict=True):
        assert abs(m - (a + b) / 2) <= 0.5
    assert half.exposure == pytest.approx(
        tuple((a + b) / 2 for a, b in zip(source.exposure, target.exposure, strict=True))
    )
    assert half.lanes_per_direction == target.lanes_per_direction
    with pytest.raises(ValueError, match="0 ≤ t ≤ 1"):
        get_domain("target@1.5")
    # A blend renders like any preset.
    world = generate_world(np.random.default_rng(0), half, 0.0, 60.0)
    assert world.cars


def test_moving_cars_never_touch_static_things_or_the_camera():
    from trainer.synth import simulate_drive
    from trainer.synth.world import footprints_overlap, rect_footprint

    # Angled and perpendicular parking (the widest footprints) and dense traffic.
    dense = get_domain("target").with_(parking_modes=(0.0, 0.5, 0.5), moving_cars_per_100m=10.0)
    for seed in range(3):
        domain = dense.with_(name=f"dense{seed}")
        drive = simulate_drive(domain, [2, 1, seed], 60)
        world = drive.world
        static = [t for t in world.things if t.motion is None]
        centres = np.array([t.position[[0, 2]] for t in static])
        polys = [rect_footprint(t.position, t.yaw, t.half_extent) for t in static]
        moving = [t for t in world.things if t.motion is not None]
        assert moving
        # The lanes belong to the moving cars: every static footprint stays off them.
        lanes_edge = world.road.lanes * world.road.lane_width
        for poly in polys:
            offsets = world.road.lateral_offset(poly)
            assert np.all(np.abs(offsets) > lanes_edge - 0.05) and np.ptp(np.sign(offsets)) == 0
        for k, t in enumerate(drive.times[::6]):
            eye = drive.T_world_cam[6 * k][[0, 2], 3]
            for car in moving:
                if not car.is_on_road(world.road, t):
                    continue
                position, yaw = car.pose_at(world.road, t)
                poly = rect_footprint(position, yaw, car.half_extent)
                near = np.nonzero(np.linalg.norm(centres - position[[0, 2]], axis=1) < 30)[0]
                assert not any(footprints_overlap(poly, polys[i]) for i in near), domain
                assert np.linalg.norm(position[[0, 2]] - eye) > 2.0  # not through the ego car
