"""Car shapes and sizes: a body, a cabin set back from the front, wheels, glass and lamps.

The car fills its KITTI box: the body spans the full length ``l`` and (almost) the full width
``w``, the roof reaches the full height ``h``, the wheels touch the ground at the box bottom.
Front and back differ in every view: the cabin sits towards the rear (a long bonnet in front, a
short boot or none behind), the front carries light headlamps and a dark grille, the back red
tail lamps and a number plate.

Object frame: KITTI's (x = front, y = down, z = the car's right side... as ``box_corners``:
corners 0, 1, 4, 5 are at +x). Faces are added body → body decals → cabin → cabin decals; that
order is a correct painter's order for every camera above the body's top (the belt line, at most
about 1.1 m), which a car-mounted camera at ≈1.65 m always is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapping.geometry.boxes import float3
from trainer.synth.mesh import EMISSIVE, GLASS, Mesh, MeshBuilder, scaled_mesh

__all__ = ["CarShape", "build_car_mesh", "build_car_mesh_exact", "sample_car_shape"]

# KITTI car statistics (mean, std) of h, w, l in metres, from the KITTI object training labels.
KITTI_CAR_MEAN = (1.53, 1.63, 3.88)
KITTI_CAR_STD = (0.14, 0.10, 0.43)

TYRE = (28.0, 28.0, 30.0)
RIM = (150.0, 150.0, 155.0)
GRILLE = (35.0, 35.0, 38.0)
HEADLAMP = (215.0, 235.0, 245.0)
TAIL_LAMP = (30.0, 30.0, 200.0)
PLATE = (235.0, 235.0, 235.0)
BUMPER = (45.0, 45.0, 48.0)
BELTS = (0.52, 0.56, 0.6)  # belt-line heights (fraction of h) of the mesh templates
CLEARANCES = (0.16, 0.2, 0.24)  # ground clearances at the mean height (m) of the templates
_BODY = (-1.0, -1.0, -1.0)  # template colour standing for the body colour
_HEAD = (-2.0, -2.0, -2.0)  # ... for the headlamps' colour
_TAIL = (-3.0, -3.0, -3.0)  # ... for the tail lamps' colour
_TEMPLATES: dict[tuple[bool, float, float], Mesh] = {}


@dataclass(frozen=True)
class CarShape:
    """Size and proportions of one car.

    Attributes:
        dims: (h, w, l) of its KITTI box, metres.
        colour: BGR body colour.
        hatchback: True for a cabin that reaches the rear (hatchback/estate/SUV), False for a
            saloon with a boot.
        belt: height of the belt line (top of the body) as a fraction of h.
        clearance: ground clearance of the body, metres.
    """

    dims: tuple[float, float, float]
    colour: tuple[float, float, float]
    hatchback: bool
    belt: float
    clearance: float


def sample_car_shape(rng: np.random.Generator, palette, weights, hatchback_share: float):
    """Draws a car with KITTI-like size statistics (length ≈ 3.2–4.8 m).

    Width and height are correlated with length (bigger cars are wider) but keep their own
    spread, so that apparent size alone does not tell depth.
    """
    z = rng.standard_normal(3)
    length = float(np.clip(KITTI_CAR_MEAN[2] + KITTI_CAR_STD[2] * z[0], 3.2, 4.8))
    rel = (length - KITTI_CAR_MEAN[2]) / KITTI_CAR_STD[2]
    width = KITTI_CAR_MEAN[1] + KITTI_CAR_STD[1] * (0.6 * rel + 0.8 * z[1])
    width = float(np.clip(width, 1.42, 1.9))
    hatchback = bool(rng.random() < hatchback_share)
    height = KITTI_CAR_MEAN[0] + KITTI_CAR_STD[0] * (0.2 * rel + 0.9 * z[2]) + 0.04 * hatchback
    height = float(np.clip(height, 1.3, 1.9))
    weights = np.asarray(weights, dtype=np.float64)
    base = np.asarray(palette[rng.choice(len(palette), p=weights / weights.sum())], float)
    colour = np.clip(base * rng.uniform(0.9, 1.1) + rng.normal(0.0, 6.0, 3), 0, 255)
    return CarShape(
        dims=(height, width, length),
        colour=float3(colour),
        hatchback=hatchback,
        belt=float(BELTS[rng.integers(len(BELTS))]),
        clearance=float(CLEARANCES[rng.integers(len(CLEARANCES))]),
    )


def _quad_grid(
    quad: Sequence[np.ndarray] | np.ndarray, u0: float, u1: float, v0: float, v1: float
) -> np.ndarray:
    """Sub-quad of the quad (a, b, c, d) (a→b = u, a→d = v) over [u0, u1] × [v0, v1]."""
    a, b, c, d = quad

    def at(u, v):
        return (1 - v) * ((1 - u) * a + u * b) + v * ((1 - u) * d + u * c)

    return np.array([at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)])


def _octagon(centre_x: float, centre_up: float, radius: float, z: float) -> np.ndarray:
    """An octagon in the x–up plane at lateral z (object frame, y = -up)."""
    t = np.arange(8) * np.pi / 4 + np.pi / 8
    return np.stack(
        [centre_x + radius * np.cos(t), -(centre_up + radius * np.sin(t)), np.full(8, z)], axis=1
    )


def build_car_mesh(shape: CarShape, headlamp=HEADLAMP, tail_lamp=TAIL_LAMP) -> Mesh:
    """The mesh of a car in its object frame (bottom centre at the origin).

    Built from a cached template of the car's proportions at the KITTI mean size, scaled per
    axis to ``shape.dims`` (normals transform with the inverse scale), which is ~100× faster
    than building it face by face. ``headlamp`` and ``tail_lamp`` are the lamps' BGR colours
    (a domain's car look; the defaults are the source domain's).
    """
    key = (shape.hatchback, shape.belt, shape.clearance)
    if key not in _TEMPLATES:
        template = CarShape(KITTI_CAR_MEAN, _BODY, shape.hatchback, shape.belt, shape.clearance)
        _TEMPLATES[key] = build_car_mesh_exact(template, _HEAD, _TAIL)
    h, w, length = shape.dims
    scale = np.array([length / KITTI_CAR_MEAN[2], h / KITTI_CAR_MEAN[0], w / KITTI_CAR_MEAN[1]])
    colours = {_BODY[0]: shape.colour, _HEAD[0]: headlamp, _TAIL[0]: tail_lamp}
    return scaled_mesh(_TEMPLATES[key], scale, colours)


def build_car_mesh_exact(shape: CarShape, headlamp=HEADLAMP, tail_lamp=TAIL_LAMP) -> Mesh:
    """The mesh of a car built face by face at its exact size (slow; see build_car_mesh)."""
    h, w, length = shape.dims
    L, W = length / 2.0 - 0.015, w / 2.0 - 0.015  # decals (≤ 12 mm proud) stay in the box
    c, b = shape.clearance, shape.belt * h
    mb = MeshBuilder()
    colour = shape.colour

    # Body: a profile in (x, up) extruded across the width; chamfered nose and tail.
    nose_top = b - 0.22 * (b - c)
    tail_top = b - 0.1 * (b - c)
    profile = np.array(
        [[-L, c], [L, c], [L, nose_top], [L - 0.22, b], [-L + 0.12, b], [-L, tail_top]]
    )
    n = len(profile)
    pts = np.concatenate(
        [
            np.stack([profile[:, 0], -profile[:, 1], np.full(n, -W)], axis=1),
            np.stack([profile[:, 0], -profile[:, 1], np.full(n, W)], axis=1),
        ]
    )
    faces = [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    faces += [list(range(n)), list(range(2 * n - 1, n - 1, -1))]
    body = mb.solid(pts, faces, colour, skip=(0,))
    front_p, front_n = body[1]  # x = +L face: (L, c, -W), (L, nose, -W), (L, nose, W), (L, c, W)
    rear_p, rear_n = body[5]  # x = -L face
    side_pos_n = body[n + 1][1]  # z = +W cap
    side_neg_n = body[n][1]  # z = -W cap

    _lamps_and_plates(mb, front_p, front_n, rear_p, rear_n, headlamp, tail_lamp)
    _wheels(mb, shape, L, W, c, b, front_n, rear_n, side_pos_n, side_neg_n)
    _cabin(mb, shape, L, W, b, colour)
    return mb.build()


def _lamps_and_plates(mb: MeshBuilder, front_p, front_n, rear_p, rear_n, headlamp, tail_lamp):
    """The decals of the body's front (x = +L) and rear (x = −L) faces."""
    # Front: headlamps at the upper corners, a grille between them, a plate below.
    quad = front_p[0], front_p[3], front_p[2], front_p[1]  # u across, v up
    mb.decal(_quad_grid(quad, 0.0, 1.0, 0.0, 0.28), front_n, BUMPER)
    for u0, u1 in ((0.04, 0.27), (0.73, 0.96)):
        mb.decal(_quad_grid(quad, u0, u1, 0.58, 0.92), front_n, headlamp, EMISSIVE, 0.01)
    mb.decal(_quad_grid(quad, 0.32, 0.68, 0.52, 0.86), front_n, GRILLE, offset=0.01)
    mb.decal(_quad_grid(quad, 0.36, 0.64, 0.08, 0.24), front_n, PLATE, offset=0.012)
    # Rear: red tail lamps at the upper corners, the plate in the middle.
    quad = rear_p[1], rear_p[2], rear_p[3], rear_p[0]
    mb.decal(_quad_grid(quad, 0.0, 1.0, 0.0, 0.25), rear_n, BUMPER)
    for u0, u1 in ((0.02, 0.25), (0.75, 0.98)):
        mb.decal(_quad_grid(quad, u0, u1, 0.55, 0.95), rear_n, tail_lamp, EMISSIVE, 0.01)
    mb.decal(_quad_grid(quad, 0.36, 0.64, 0.3, 0.55), rear_n, PLATE, offset=0.01)


def _wheels(mb: MeshBuilder, shape: CarShape, L, W, c, b, front_n, rear_n, side_pos_n,
            side_neg_n) -> None:  # fmt: skip
    """Tyres and rims on both sides, and the tyres seen below the front and rear bumpers."""
    length = shape.dims[2]
    # Wheels: tyres and rims on both sides, reaching the ground below the body.
    radius = min(0.33, 0.42 * b)
    overhang_front, overhang_rear = 0.2 * length, 0.18 * length
    axles = (L - overhang_front, -L + overhang_rear)
    for side_n, z in ((side_pos_n, W), (side_neg_n, -W)):
        for x in axles:
            mb.decal(_octagon(x, radius, radius, z), side_n, TYRE, inside=False)
            mb.decal(_octagon(x, radius, 0.58 * radius, z), side_n, RIM, offset=0.012)
    # Tyres seen from the front and the back, below the bumper.
    for face_n, x in ((front_n, L), (rear_n, -L)):
        for z0, z1 in ((-W + 0.08, -W + 0.3), (W - 0.3, W - 0.08)):
            quad = np.array([[x, 0.0, z0], [x, 0.0, z1], [x, -c, z1], [x, -c, z0]])
            mb.decal(quad, face_n, TYRE, offset=-0.05, inside=False)


def _cabin(mb: MeshBuilder, shape: CarShape, L, W, b, colour) -> None:
    """The cabin on the body top, with its windscreen, rear window and side windows."""
    h, _, length = shape.dims
    # Cabin: a frustum on the body top, set back from the front; roof narrower than the base.
    if shape.hatchback:
        x_rear, x_front = -L + 0.1, L - 0.36 * length
        rear_slope, front_slope = 0.18, 0.62
    else:
        x_rear, x_front = -L + 0.2 * length, L - 0.33 * length
        rear_slope, front_slope = 0.4, 0.6
    wc, wt = W - 0.05, W - 0.17
    base = [[x_rear, -b, -wc], [x_front, -b, -wc], [x_front, -b, wc], [x_rear, -b, wc]]
    top = [
        [x_rear + rear_slope, -h, -wt],
        [x_front - front_slope, -h, -wt],
        [x_front - front_slope, -h, wt],
        [x_rear + rear_slope, -h, wt],
    ]
    cab_pts = np.array(base + top)
    cab_faces = [[0, 1, 2, 3], [4, 5, 6, 7], [1, 2, 6, 5], [0, 3, 7, 4], [3, 2, 6, 7], [0, 1, 5, 4]]
    cabin = mb.solid(cab_pts, cab_faces, colour, skip=(0,))
    glass = (70.0, 60.0, 55.0)
    windshield, wn = cabin[2]  # +x: (1, 2, 6, 5): bottom edge 1→2, top 5→6
    mb.decal(_quad_grid(windshield[[0, 1, 2, 3]], 0.05, 0.95, 0.06, 0.94), wn, glass, GLASS)
    rear_glass, rn = cabin[3]  # −x: (0, 3, 7, 4)
    mb.decal(_quad_grid(rear_glass[[0, 1, 2, 3]], 0.06, 0.94, 0.1, 0.9), rn, glass, GLASS)
    for k in (4, 5):  # sides: (3, 2, 6, 7) and (0, 1, 5, 4): rear→front along u
        p, sn = cabin[k]
        mb.decal(_quad_grid(p[[0, 1, 2, 3]], 0.04, 0.47, 0.1, 0.86), sn, glass, GLASS)
        mb.decal(_quad_grid(p[[0, 1, 2, 3]], 0.53, 0.93, 0.1, 0.86), sn, glass, GLASS)
