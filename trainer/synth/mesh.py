"""Flat-shaded polygon meshes: the only primitive the synthetic world is made of.

A :class:`Mesh` is a list of planar convex polygons ("faces") in an object frame with KITTI
object axes (x = front / along the object, y = down, z = to the side), each with an outward
normal used for back-face culling and shading. Meshes are built part by part with
:class:`MeshBuilder`: convex solids (boxes, extruded profiles, frusta) get their normals
oriented outwards automatically, and "decals" (windows, lamps, plates, wheels) are polygons laid
just in front of a face that share its normal, so they are culled together with it and drawn
after it.

Faces of one mesh are drawn in the order they were added; the builder's order is part of the
model (for a car: body, body decals, cabin, cabin decals), which is correct because the camera
is always above the body's top face (see ``trainer.synth.cars``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from mapping.geometry.boxes import float3

__all__ = [
    "DIFFUSE",
    "EMISSIVE",
    "GLASS",
    "Mesh",
    "MeshBuilder",
    "box_solid",
    "quads_mesh",
    "scaled_mesh",
]

DIFFUSE, EMISSIVE, GLASS = 0, 1, 2  # materials: shaded, self-lit (lamps), glass (sky reflection)


@dataclass(frozen=True)
class Mesh:
    """Convex planar faces in an object frame.

    Attributes:
        vertices: (V, 3) float64 vertex positions, metres.
        faces: tuple of F int arrays of vertex indices (each ≥ 3, a convex polygon).
        normals: (F, 3) unit outward normals.
        colours: (F, 3) float base colours, BGR 0..255.
        materials: (F,) int8, one of DIFFUSE, EMISSIVE, GLASS.
        batches: (F,) int32 batch id; consecutive faces with the same id (same normal, colour
            and material, non-overlapping) are drawn with one fill call (building windows).
        writes_id: (F,) bool: the face writes the instance id (False for decals that lie
            inside their parent face, which already wrote it).
        first: (F,) index of the first vertex of every face (a point on its plane).
        centres: (F, 3) mean vertex of every face.
        runs: (start, stop) face ranges of equal batch id, in drawing order.
        flat: all faces' vertex indices, concatenated.
        starts: (F,) offset of every face in ``flat`` (for ``np.ufunc.reduceat``).
    """

    vertices: np.ndarray
    faces: tuple[np.ndarray, ...]
    normals: np.ndarray
    colours: np.ndarray
    materials: np.ndarray
    batches: np.ndarray
    writes_id: np.ndarray

    first: np.ndarray
    centres: np.ndarray
    runs: tuple[tuple[int, int], ...]
    flat: np.ndarray
    starts: np.ndarray


def scaled_mesh(
    mesh: Mesh, scale: np.ndarray | Sequence[float], colour_map: dict | None = None
) -> Mesh:
    """``mesh`` scaled per axis by ``scale`` (3,) (normals transform with the inverse scale).

    Args:
        mesh: the template.
        scale: (3,) positive factors along x, y, z.
        colour_map: optional replacement colours: faces whose blue channel equals a key (a
            negative placeholder) get that colour.
    """
    scale = np.asarray(scale, dtype=np.float64)
    normals = mesh.normals / scale
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colours = mesh.colours
    if colour_map:
        colours = colours.copy()
        for key, colour in colour_map.items():
            colours[colours[:, 0] == key] = colour
    return replace(
        mesh,
        vertices=mesh.vertices * scale,
        normals=normals,
        centres=mesh.centres * scale,
        colours=colours,
    )


def quads_mesh(vertices: np.ndarray, normals: np.ndarray, colours: np.ndarray) -> Mesh:
    """A mesh of M independent quads (M, 4, 3) with normals (M, 3) and colours (M, 3), built
    without a builder (ground strips: hundreds of quads). Every quad writes instance ids."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 4, 3)
    m = len(vertices)
    idx = np.arange(4 * m).reshape(m, 4)
    return Mesh(
        vertices=vertices.reshape(-1, 3),
        faces=tuple(idx),
        normals=np.asarray(normals, dtype=np.float64).reshape(m, 3),
        colours=np.asarray(colours, dtype=np.float64).reshape(m, 3),
        materials=np.zeros(m, dtype=np.int8),
        batches=np.arange(m, dtype=np.int32),
        writes_id=np.ones(m, dtype=bool),
        first=idx[:, 0].copy(),
        centres=vertices.mean(axis=1),
        runs=tuple((k, k + 1) for k in range(m)),
        flat=idx.ravel(),
        starts=idx[:, 0].copy(),
    )


class MeshBuilder:
    """Accumulates faces; :meth:`build` freezes them into a :class:`Mesh`."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._count = 0
        self._faces: list[np.ndarray] = []
        self._normals: list[np.ndarray] = []
        self._colours: list[tuple[float, float, float]] = []
        self._materials: list[int] = []
        self._batches: list[int] = []
        self._writes_id: list[bool] = []
        self._next_batch = 0

    def _add_vertices(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        idx = np.arange(self._count, self._count + len(points))
        self._vertices.append(points)
        self._count += len(points)
        return idx

    def _add_face(self, idx, normal, colour, material, writes_id, batch=None) -> None:
        self._faces.append(np.asarray(idx, dtype=np.int64))
        self._normals.append(np.asarray(normal, dtype=np.float64))
        self._colours.append(float3(colour))
        self._materials.append(int(material))
        self._writes_id.append(bool(writes_id))
        if batch is None:
            batch = self._next_batch
            self._next_batch += 1
        self._batches.append(batch)

    def solid(
        self,
        points: np.ndarray,
        faces: list[list[int]],
        colour,
        material: int = DIFFUSE,
        skip: tuple[int, ...] = (),
        colours: Mapping[int, Sequence[float] | np.ndarray] | None = None,
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Adds a convex solid; returns (vertex positions (n, 3), normal) of every face.

        Args:
            points: (V, 3) vertices of the solid.
            faces: vertex index lists (into ``points``), one per face, any winding.
            colour: BGR base colour of all faces.
            material: material of all faces.
            skip: indices of faces never to draw (hidden: bottoms).
            colours: per-face colour overrides.
        """
        points = np.asarray(points, dtype=np.float64)
        centre = points.mean(axis=0)
        idx = self._add_vertices(points)
        first3 = np.array([f[:3] for f in faces])  # (F, 3) vertex indices
        p0, p1, p2 = points[first3[:, 0]], points[first3[:, 1]], points[first3[:, 2]]
        normals = np.cross(p1 - p0, p2 - p0)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        assert np.all(norm > 1e-12), "degenerate face"
        normals /= norm
        face_centres = np.array([points[f].mean(axis=0) for f in faces])
        flip = np.einsum("fk,fk->f", normals, face_centres - centre) < 0
        normals[flip] *= -1.0
        out = []
        for k, face in enumerate(faces):
            out.append((points[face], normals[k]))
            if k in skip:
                continue
            c = colour if colours is None or k not in colours else colours[k]
            self._add_face(idx[face], normals[k], c, material, writes_id=True)
        return out

    def decal(
        self,
        polygon: np.ndarray,
        normal: np.ndarray,
        colour,
        material: int = DIFFUSE,
        offset: float = 0.006,
        inside: bool = True,
    ) -> None:
        """Adds a polygon ``offset`` metres in front of a face with outward ``normal``.

        Args:
            polygon: (n, 3) convex polygon lying on (or near) the parent face.
            normal: (3,) the parent face's outward normal.
            colour: BGR colour.
            material: material.
            offset: distance in front of the parent plane, metres.
            inside: the polygon lies inside the parent face (does not write instance ids).
        """
        normal = np.asarray(normal, dtype=np.float64)
        idx = self._add_vertices(np.asarray(polygon, dtype=np.float64) + offset * normal)
        self._add_face(idx, normal, colour, material, writes_id=not inside)

    def decal_batch(self, polygons: np.ndarray, normal: np.ndarray, colour, offset=0.02) -> None:
        """Adds many non-overlapping decals (m, n, 3) inside one face, drawn in one call."""
        polygons = np.asarray(polygons, dtype=np.float64)
        if len(polygons) == 0:
            return
        batch = self._next_batch
        self._next_batch += 1
        normal = np.asarray(normal, dtype=np.float64)
        m, n = polygons.shape[:2]
        idx = self._add_vertices(polygons.reshape(-1, 3) + offset * normal).reshape(m, n)
        for face in idx:
            self._add_face(face, normal, colour, DIFFUSE, writes_id=False, batch=batch)

    def build(self) -> Mesh:
        vertices = np.concatenate(self._vertices) if self._vertices else np.zeros((0, 3))
        batches = np.array(self._batches, dtype=np.int32)
        runs, start = [], 0
        for k in range(1, len(batches) + 1):
            if k == len(batches) or batches[k] != batches[start]:
                runs.append((start, k))
                start = k
        return Mesh(
            vertices=vertices,
            faces=tuple(self._faces),
            normals=np.array(self._normals, dtype=np.float64).reshape(-1, 3),
            colours=np.array(self._colours, dtype=np.float64).reshape(-1, 3),
            materials=np.array(self._materials, dtype=np.int8),
            batches=batches,
            writes_id=np.array(self._writes_id, dtype=bool),
            first=np.array([f[0] for f in self._faces], dtype=np.int64),
            centres=_face_centres(vertices, self._faces),
            runs=tuple(runs),
            flat=np.concatenate(self._faces) if self._faces else np.zeros(0, dtype=np.int64),
            starts=np.concatenate([[0], np.cumsum([len(f) for f in self._faces])[:-1]]).astype(
                np.int64
            )
            if self._faces
            else np.zeros(0, dtype=np.int64),
        )


def _face_centres(vertices: np.ndarray, faces: list[np.ndarray]) -> np.ndarray:
    """(F, 3) mean vertex of every face."""
    if not faces:
        return np.zeros((0, 3))
    flat = np.concatenate(faces)
    counts = np.array([len(f) for f in faces])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return np.add.reduceat(vertices[flat], starts, axis=0) / counts[:, None]


def box_solid(
    builder: MeshBuilder, lo, hi, colour, skip_bottom: bool = True, colours=None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Adds an axis-aligned box [lo, hi] (object frame, y down); returns its faces.

    Face order: 0 bottom (y = hi), 1 top (y = lo), 2 +x, 3 −x, 4 +z, 5 −z.
    """
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    pts = np.array(
        [
            [x0, y1, z0],
            [x1, y1, z0],
            [x1, y1, z1],
            [x0, y1, z1],
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y0, z1],
            [x0, y0, z1],
        ]
    )
    faces = [[0, 1, 2, 3], [4, 5, 6, 7], [1, 2, 6, 5], [0, 3, 7, 4], [3, 2, 6, 7], [0, 1, 5, 4]]
    return builder.solid(pts, faces, colour, skip=(0,) if skip_bottom else (), colours=colours)
