"""Car shapes: sizes like KITTI's, meshes that fill their boxes, fronts that differ from backs."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.synth.cars import (
    HEADLAMP,
    TAIL_LAMP,
    CarShape,
    build_car_mesh,
    build_car_mesh_exact,
    sample_car_shape,
)
from trainer.synth.domains import get_domain
from trainer.synth.mesh import EMISSIVE


def _shapes(n: int) -> list[CarShape]:
    rng = np.random.default_rng(0)
    dom = get_domain("source")
    return [
        sample_car_shape(rng, dom.car_palette, dom.car_palette_weights, dom.hatchback_share)
        for _ in range(n)
    ]


def test_sizes_follow_kitti_statistics():
    dims = np.array([s.dims for s in _shapes(3000)])
    h, w, length = dims.T
    assert abs(h.mean() - 1.53) < 0.05 and abs(w.mean() - 1.63) < 0.04
    assert abs(length.mean() - 3.88) < 0.06
    assert length.min() >= 3.2 and length.max() <= 4.8
    assert length.std() > 0.35  # compacts to estates, not one size
    # Size is not a function of length alone (apparent size must not give depth away).
    assert np.corrcoef(length, w)[0, 1] < 0.8 and h.std() > 0.1


@pytest.mark.parametrize("exact", [False, True])
def test_mesh_fills_its_kitti_box(exact):
    for shape in _shapes(20):
        mesh = build_car_mesh_exact(shape) if exact else build_car_mesh(shape)
        h, w, length = shape.dims
        lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        # Inside the box (object frame: x length, y down with bottom at 0, z width) ...
        assert lo[0] >= -length / 2 - 1e-9 and hi[0] <= length / 2 + 1e-9
        assert lo[1] >= -h - 1e-9 and hi[1] <= 1e-9
        assert lo[2] >= -w / 2 - 1e-9 and hi[2] <= w / 2 + 1e-9
        # ... and reaching its extremes (within 4 cm; the wheels touch the ground).
        np.testing.assert_allclose([lo[0], hi[0]], [-length / 2, length / 2], atol=0.04)
        np.testing.assert_allclose([lo[1], hi[1]], [-h, 0.0], atol=0.04)
        np.testing.assert_allclose([lo[2], hi[2]], [-w / 2, w / 2], atol=0.04)


def test_normals_point_outwards_and_are_unit():
    mesh = build_car_mesh(_shapes(1)[0])
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-9)
    # Every face's normal points away from the car's centre (convex parts around it).
    centre = np.array([0.0, -0.5, 0.0])
    outward = np.einsum("fk,fk->f", mesh.normals, mesh.centres - centre)
    assert np.mean(outward > 0) > 0.95


def test_front_has_headlamps_and_back_has_tail_lamps():
    for shape in _shapes(5):
        mesh = build_car_mesh(shape)
        lamps = mesh.materials == EMISSIVE
        head = lamps & np.all(np.isclose(mesh.colours, HEADLAMP), axis=1)
        tail = lamps & np.all(np.isclose(mesh.colours, TAIL_LAMP), axis=1)
        assert head.sum() == 2 and tail.sum() == 2
        # Headlamps face +x (the box's front, KITTI corners 0, 1, 4, 5), tail lamps −x.
        assert np.all(mesh.normals[head, 0] > 0.99) and np.all(mesh.centres[head, 0] > 0)
        assert np.all(mesh.normals[tail, 0] < -0.99) and np.all(mesh.centres[tail, 0] < 0)
    # The cabin is set back: the roof's centre lies behind the middle of the car.
    shape = _shapes(1)[0]
    mesh = build_car_mesh(shape)
    roof = mesh.normals[:, 1] < -0.99
    top = mesh.centres[:, 1] < -shape.dims[0] + 0.01
    assert np.all(mesh.centres[roof & top, 0] < 0.05)


def test_a_domain_recolours_the_lamps_and_the_template_matches_the_exact_mesh():
    shape = _shapes(1)[0]
    amber = (90.0, 150.0, 225.0)
    mesh = build_car_mesh(shape, tail_lamp=amber)
    exact = build_car_mesh_exact(shape, tail_lamp=amber)
    for m in (mesh, exact):
        lamps = m.materials == EMISSIVE
        assert (lamps & np.all(np.isclose(m.colours, amber), axis=1)).sum() == 2
        assert not (lamps & np.all(np.isclose(m.colours, TAIL_LAMP), axis=1)).any()
        assert (lamps & np.all(np.isclose(m.colours, HEADLAMP), axis=1)).sum() == 2
    # No placeholder colour survives the template's substitution.
    assert mesh.colours.min() >= 0
    np.testing.assert_allclose(np.sort(mesh.colours, axis=0), np.sort(exact.colours, axis=0))
    # The source domain's lamps are the defaults (its images stay what they were).
    source = get_domain("source")
    assert tuple(map(float, source.tail_lamp_colour)) == TAIL_LAMP
    assert tuple(map(float, source.headlamp_colour)) == HEADLAMP
    assert get_domain("target").tail_lamp_colour != source.tail_lamp_colour
