"""Meshes of everything that is not a car: buildings, trees, poles, signs, hedges, ground strips."""

from __future__ import annotations

import numpy as np

from trainer.synth.mesh import EMISSIVE, Mesh, MeshBuilder, box_solid, quads_mesh, scaled_mesh

__all__ = [
    "build_building",
    "build_ground_quads",
    "build_hedge",
    "build_pole",
    "build_sign",
    "build_tree",
]


def build_building(
    rng: np.random.Generator,
    length: float,
    depth: float,
    height: float,
    colour,
    window_colour,
    facade_sign: int,
) -> Mesh:
    """A box building (object x along the street, z across, bottom at y = 0) with windows.

    Args:
        rng: for window layout and colour variation.
        length, depth, height: metres (x, z, up).
        colour: BGR facade colour.
        window_colour: BGR glass colour.
        facade_sign: +1 if the street facade is the +z face, −1 if it is the −z face.
    """
    mb = MeshBuilder()
    L, D = length / 2, depth / 2
    faces = box_solid(mb, (-L, -height, -D), (L, 0.0, D), colour)
    floor_h = rng.uniform(2.8, 3.4)
    col_w = rng.uniform(2.2, 3.6)
    win_w, win_h = col_w * rng.uniform(0.35, 0.6), floor_h * rng.uniform(0.35, 0.55)
    ground_floor = rng.uniform(0.5, 1.2)  # extra height of a shop floor
    cornice = rng.uniform(0.25, 0.6)  # a darker band under the roof and a plinth at the bottom
    band_colour = np.asarray(colour, dtype=np.float64) * rng.uniform(0.7, 0.85)
    # Faces: 2 = +x, 3 = -x, 4 = +z, 5 = -z (see box_solid).
    for k, (u_len, axis) in ((2, (D, 2)), (3, (D, 2)), (4, (L, 0)), (5, (L, 0))):
        points, normal = faces[k]
        for y0, y1 in ((height - cornice, height), (0.0, 0.45)):
            band = np.broadcast_to(points[0], (4, 3)).copy()
            band[:, axis] = np.array([-1.0, 1.0, 1.0, -1.0]) * u_len
            band[:, 1] = -np.array([y0, y0, y1, y1])
            mb.decal(band, normal, band_colour, offset=0.01)
        n_cols = int((2 * u_len - 0.6) // col_w)
        n_rows = int((height - ground_floor - 0.6) // floor_h)
        if n_cols < 1 or n_rows < 1:
            continue
        plane = points[0]
        us = (np.arange(n_cols) - (n_cols - 1) / 2) * col_w
        vs = ground_floor + (np.arange(n_rows) + 0.5) * floor_h
        du = np.array([-1.0, 1.0, 1.0, -1.0]) * win_w / 2
        dv = np.array([-1.0, -1.0, 1.0, 1.0]) * win_h / 2
        quads = np.broadcast_to(plane, (n_rows, n_cols, 4, 3)).copy()
        quads[..., axis] = us[None, :, None] + du
        quads[..., 1] = -(vs[:, None, None] + dv)
        quads = quads.reshape(-1, 4, 3)
        mb.decal_batch(quads, normal, window_colour)
        if ((k == 4 and facade_sign > 0) or (k == 5 and facade_sign < 0)) and u_len > 2.0:
            door_u = rng.uniform(-u_len + 1.5, u_len - 1.5)
            door = []
            for du, v in ((-0.7, 0.0), (0.7, 0.0), (0.7, 2.3), (-0.7, 2.3)):
                p = plane.copy()
                p[axis] = door_u + du
                p[1] = -v
                door.append(p)
            mb.decal(np.array(door), normal, np.asarray(window_colour) * 0.6, offset=0.02)
    return mb.build()


_TREE_TEMPLATES: dict[tuple, Mesh] = {}
TREE_VARIANTS = 6  # canopy shapes per colour pair


def build_tree(rng: np.random.Generator, trunk_colour, foliage_colour, max_radius: float) -> Mesh:
    """A street tree: a square trunk and a low-poly convex canopy above 2.3 m.

    One of :data:`TREE_VARIANTS` cached templates (canopy radius 2 m), scaled to a canopy
    radius of 1.3–2.6 m (at most ``max_radius``) and a height factor of 0.9–1.25.
    """
    key = (tuple(trunk_colour), tuple(foliage_colour), int(rng.integers(TREE_VARIANTS)))
    if key not in _TREE_TEMPLATES:
        _TREE_TEMPLATES[key] = _tree_template(
            np.random.default_rng(key[2]), trunk_colour, foliage_colour
        )
    radius = min(max_radius, rng.uniform(1.3, 2.6))
    return scaled_mesh(_TREE_TEMPLATES[key], (radius / 2, rng.uniform(0.9, 1.25), radius / 2))


def _tree_template(rng: np.random.Generator, trunk_colour, foliage_colour) -> Mesh:
    mb = MeshBuilder()
    t = rng.uniform(0.14, 0.2)
    crown_base = rng.uniform(2.6, 3.2)
    box_solid(mb, (-t, -crown_base - 0.3, -t), (t, 0.0, t), trunk_colour)
    radius = 2.0
    top = crown_base + rng.uniform(1.8, 3.5) * radius / 2
    n = 8
    ang = np.arange(n) * 2 * np.pi / n + rng.uniform(0, np.pi / 4)
    rings = []
    for r, y in ((0.55, crown_base), (1.0, crown_base + 0.4 * (top - crown_base)), (0.6, top)):
        rings.append(
            np.stack([r * radius * np.cos(ang), np.full(n, -y), r * radius * np.sin(ang)], 1)
        )
    apex = np.array([[0.0, -(top + 0.3 * radius), 0.0]])
    pts = np.concatenate([*rings, apex])
    faces = [list(range(n))[::-1]]
    for ring in range(2):
        for i in range(n):
            j = (i + 1) % n
            faces.append([ring * n + i, ring * n + j, (ring + 1) * n + j, (ring + 1) * n + i])
    faces += [[2 * n + i, 2 * n + (i + 1) % n, 3 * n] for i in range(n)]
    foliage = np.asarray(foliage_colour, dtype=np.float64)
    colours = {k: np.clip(foliage * rng.uniform(0.8, 1.15), 0, 255) for k in range(len(faces))}
    mb.solid(pts, faces, foliage, colours=colours)
    return mb.build()


def build_pole(rng: np.random.Generator, colour, height: float) -> Mesh:
    """A lamp post: a thin square pole with a lamp head reaching towards the street (+z)."""
    mb = MeshBuilder()
    t = 0.08
    box_solid(mb, (-t, -height, -t), (t, 0.0, t), colour)
    box_solid(mb, (-0.12, -height - 0.05, t), (0.12, -height + 0.15, 1.2), colour)
    mb.decal(
        np.array(
            [
                [-0.1, -height + 0.15, 0.9],
                [0.1, -height + 0.15, 0.9],
                [0.1, -height + 0.15, 1.15],
                [-0.1, -height + 0.15, 1.15],
            ]
        ),
        np.array([0.0, 1.0, 0.0]),
        (200, 235, 245),
        EMISSIVE,
    )
    return mb.build()


def build_sign(rng: np.random.Generator, pole_colour) -> Mesh:
    """A sign post with a square plate (faces ±x) at about 2.2 m."""
    mb = MeshBuilder()
    t = 0.04
    box_solid(mb, (-t, -2.3, -t), (t, 0.0, t), pole_colour)
    plate = [(190, 110, 30), (40, 40, 200), (230, 230, 230), (30, 190, 230)][rng.integers(4)]
    box_solid(mb, (-0.03, -2.8, -0.35), (0.03, -2.1, 0.35), plate)
    return mb.build()


def build_hedge(length: float, depth: float, height: float, colour) -> Mesh:
    """A hedge or low wall: a box (x along its length)."""
    mb = MeshBuilder()
    box_solid(mb, (-length / 2, -height, -depth / 2), (length / 2, 0.0, depth / 2), colour)
    return mb.build()


def build_ground_quads(quads: np.ndarray, colours: np.ndarray, height: float = 0.0) -> Mesh:
    """Flat ground quads (M, 4, 2) (x, z) at y = −height, normals up, with colours (M, 3)."""
    quads = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)
    m = len(quads)
    vertices = np.zeros((m, 4, 3))
    vertices[..., 0], vertices[..., 1], vertices[..., 2] = quads[..., 0], -height, quads[..., 1]
    return quads_mesh(vertices, np.tile([0.0, -1.0, 0.0], (m, 1)), colours)
