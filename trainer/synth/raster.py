"""Rasterising meshes: near-plane clipping, projection, flat shading, haze, instance ids.

Vertices are projected with :func:`mapping.geometry.camera.project_points` (the camera's full ``P``).
Faces that cross the near plane are clipped against it in 3D first (Sutherland–Hodgman against
``w = P[2] · [p; 1] ≥ near``, the same depth that :func:`mapping.geometry.boxes.project_boxes` clips
at); faces whose projections reach far outside the image are clipped to a guard band, so
the fixed-point coordinates handed to OpenCV stay small. Faces are filled with
``cv2.fillConvexPoly`` at 1/16-pixel precision (OpenCV's pixel centres are integers, like
KITTI's 0-based box coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from mapping.geometry.camera import Camera, project_points
from mapping.geometry.transforms import invert_transform
from trainer.synth.mesh import EMISSIVE, GLASS, Mesh
from trainer.synth.world import Lighting

__all__ = ["View", "clip_polygon", "draw_mesh", "shade"]

SHIFT = 4  # fixed-point bits of the polygon coordinates given to OpenCV
SCALE = float(1 << SHIFT)


@dataclass(frozen=True)
class View:
    """A camera placed in the ground frame, with the light of the world.

    Attributes:
        camera: intrinsics and image size.
        T_world_cam: (4, 4) pose of the reference camera in the ground frame.
        lighting: the world's light.
        near: near-plane depth, metres.
    """

    camera: Camera
    T_world_cam: np.ndarray
    lighting: Lighting
    near: float = 0.3

    @cached_property
    def T_cam_world(self) -> np.ndarray:
        return invert_transform(self.T_world_cam)

    @cached_property
    def centre_world(self) -> np.ndarray:
        """(3,) optical centre of the image camera (camera 2) in the ground frame."""
        return self.T_world_cam[:3, :3] @ self.camera.center + self.T_world_cam[:3, 3]


def clip_polygon(points: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman step: keeps the part of a convex polygon where ``dist ≥ 0``.

    Args:
        points: (n, k) polygon vertices (any dimension k).
        dist: (n,) signed distances to the clipping plane (linear in the points).

    Returns:
        (m, k) clipped polygon (m may be 0).
    """
    out = []
    n = len(points)
    for i in range(n):
        j = (i + 1) % n
        di, dj = dist[i], dist[j]
        if di >= 0:
            out.append(points[i])
        if (di >= 0) != (dj >= 0):
            t = di / (di - dj)
            out.append(points[i] + t * (points[j] - points[i]))
    return np.array(out).reshape(-1, points.shape[1])


def _guard_clip(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Clips a projected convex polygon (n, 2) to a guard band around the image."""
    gx, gy = 2.0 * width, 2.0 * height
    for axis, lo, hi in ((0, -gx, width + gx), (1, -gy, height + gy)):
        if len(uv):
            uv = clip_polygon(uv, uv[:, axis] - lo)
        if len(uv):
            uv = clip_polygon(uv, hi - uv[:, axis])
    return uv


def _clip_face(
    verts_cam: np.ndarray,
    w: np.ndarray,
    near: float,
    P: np.ndarray,
    offset: np.ndarray,
    limit: float,
    camera: Camera,
) -> np.ndarray | None:
    """Fixed-point image polygon of one face after near-plane and guard-band clipping."""
    if np.all(w > near):
        pts = project_points(P, verts_cam)[0] - offset
    else:
        clipped = clip_polygon(verts_cam, w - near)
        if len(clipped) < 3:
            return None
        pts = project_points(P, clipped)[0] - offset
    if np.abs(pts).max() > limit:
        pts = _guard_clip(pts, camera.width, camera.height)
        if len(pts) < 3:
            return None
    return np.round(pts * SCALE).astype(np.int32)


def shade(
    normals_world: np.ndarray,
    colours: np.ndarray,
    materials: np.ndarray,
    lighting: Lighting,
    distance: np.ndarray,
) -> np.ndarray:
    """Flat shading with sun, sky and haze.

    Args:
        normals_world: (F, 3) unit normals in the ground frame (y down).
        colours: (F, 3) base colours, BGR 0..255.
        materials: (F,) materials.
        lighting: the light.
        distance: (F,) distance of each face from the camera, metres (for haze).

    Returns:
        (F, 3) float colours 0..255.
    """
    lam = np.clip(normals_world @ lighting.sun, 0.0, None)
    up = np.clip(-normals_world[:, 1], -1.0, 1.0)
    light = lighting.ambient * (0.78 + 0.22 * up) + lighting.sun_strength * lam
    out = colours * (light * lighting.exposure)[:, None] * lighting.tint
    emissive = materials == EMISSIVE
    out[emissive] = colours[emissive] * min(1.1, 1.1 * lighting.exposure)
    glass = materials == GLASS
    if np.any(glass):
        sky = lighting.sky_horizon * (0.25 + 0.2 * up[glass, None]) * lighting.exposure
        out[glass] = out[glass] * 0.75 + sky
    haze = 1.0 - np.exp(-distance / lighting.haze_distance)
    out = out * (1.0 - haze)[:, None] + lighting.sky_horizon * haze[:, None]
    return np.clip(out, 0.0, 255.0)


def draw_mesh(
    view: View,
    mesh: Mesh,
    T_world_obj: np.ndarray,
    image: np.ndarray | None,
    ids: np.ndarray | None,
    instance_id: int = 0,
    offset: tuple[float, float] = (0.0, 0.0),
    max_distance: float | None = None,
    details: bool = True,
) -> int:
    """Draws the front-facing faces of a mesh, in order, into an image and/or an id buffer.

    Args:
        view: camera, pose and light.
        mesh: the mesh, in its object frame.
        T_world_obj: (4, 4) pose of the object in the ground frame.
        image: (H, W, 3) uint8 BGR target, or None.
        ids: (H, W) integer instance-id target, or None; faces with ``writes_id`` write
            ``instance_id`` there.
        instance_id: the id written.
        offset: (x, y) pixel offset subtracted from the projections (to draw into a crop).
        max_distance: skip faces whose centre is farther than this from the camera.
        details: draw decals that lie inside their parent faces (False for objects a few
            pixels tall, where they would not show).

    Returns:
        The number of faces drawn.
    """
    if len(mesh.faces) == 0:
        return 0
    todo = _faces_to_draw(view, mesh, T_world_obj, image is not None, offset, max_distance,
                          details)  # fmt: skip
    if todo is None:
        return 0
    return _fill_faces(view, mesh, todo, image, ids, instance_id)


@dataclass
class _Faces:
    """The faces of one mesh to draw, and what drawing them needs (see :func:`draw_mesh`)."""

    candidates: list[int]  # face indices, in the mesh's order
    simple: list[bool]  # per face: wholly in front and inside the guard band
    fixed: np.ndarray  # (V, 2) int32 fixed-point pixel coordinates of such faces' vertices
    verts: np.ndarray  # (V, 3) camera frame (for faces that need clipping)
    w: np.ndarray  # (V,) depths
    offset: np.ndarray  # (2,) pixel offset
    limit: float  # guard band, pixels
    colours: np.ndarray | None  # (F, 3) shaded colours (None: no image)


def _faces_to_draw(view: View, mesh: Mesh, T_world_obj, shaded: bool, offset, max_distance,
                   details: bool) -> _Faces | None:  # fmt: skip
    """The front-facing faces with a vertex in front of the near plane (None: none)."""
    camera, near = view.camera, view.near
    T_cam_obj = view.T_cam_world @ T_world_obj
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    verts = mesh.vertices @ R.T + t  # (V, 3) camera frame
    uv, w = project_points(camera.P, verts)
    centres = mesh.centres @ R.T + t  # (F, 3)
    eye = camera.center
    normals_cam = mesh.normals @ R.T
    facing = np.einsum("fk,fk->f", normals_cam, eye - verts[mesh.first]) > 0
    distance = np.linalg.norm(centres - eye, axis=1)
    if max_distance is not None:
        facing &= distance < max_distance
    if not np.any(facing) or w.max() <= near:
        return None
    colours = None
    if shaded:
        normals_world = mesh.normals @ (T_world_obj[:3, :3]).T
        colours = shade(normals_world, mesh.colours, mesh.materials, view.lighting, distance)
    front = w > near
    front_flat = front[mesh.flat]
    any_front = np.logical_or.reduceat(front_flat, mesh.starts)
    all_front = np.logical_and.reduceat(front_flat, mesh.starts)
    candidates = np.nonzero(facing & any_front & (mesh.writes_id | details))[0]
    if len(candidates) == 0:
        return None
    offset = np.asarray(offset, dtype=np.float64)
    uv = uv - offset
    limit = 8.0 * max(camera.width, camera.height)
    # Fast path: faces wholly in front of the near plane and inside the guard band are drawn
    # from fixed-point vertex coordinates computed once for the whole mesh.
    inside = np.zeros(len(w), dtype=bool)
    inside[front] = np.abs(uv[front]).max(axis=1) <= limit
    simple = np.logical_and.reduceat(inside[mesh.flat], mesh.starts) & all_front
    fixed = np.zeros((len(w), 2), dtype=np.int32)
    fixed[inside] = np.round(uv[inside] * SCALE).astype(np.int32)
    return _Faces(candidates.tolist(), simple.tolist(), fixed, verts, w, offset, limit, colours)


def _fill_faces(view: View, mesh: Mesh, todo: _Faces, image, ids, instance_id: int) -> int:
    """Fills the faces, one OpenCV call per batch of faces of one colour; returns how many."""
    camera, near, P = view.camera, view.near, view.camera.P
    batches, faces, colours = mesh.batches, mesh.faces, todo.colours
    cand, simple_l = todo.candidates, todo.simple
    drawn = 0
    polys: list[np.ndarray] = []
    for n, k in enumerate(cand):
        idx = faces[k]
        if simple_l[k]:
            polys.append(todo.fixed[idx])
        else:
            pts = _clip_face(todo.verts[idx], todo.w[idx], near, P, todo.offset, todo.limit,
                             camera)  # fmt: skip
            if pts is not None:
                polys.append(pts)
        if n + 1 < len(cand) and batches[cand[n + 1]] == batches[k]:
            continue
        if not polys:
            continue
        drawn += len(polys)
        write_id = ids is not None and mesh.writes_id[k]
        if len(polys) == 1:
            if image is not None:
                assert colours is not None  # shaded whenever there is an image
                cv2.fillConvexPoly(image, polys[0], colours[k].tolist(), cv2.LINE_8, SHIFT)
            if write_id:
                cv2.fillConvexPoly(ids, polys[0], instance_id, cv2.LINE_8, SHIFT)
        else:
            if image is not None:
                assert colours is not None
                cv2.fillPoly(image, polys, colours[k].tolist(), cv2.LINE_8, SHIFT)
            if write_id:
                cv2.fillPoly(ids, polys, instance_id, cv2.LINE_8, SHIFT)
        polys = []
    return drawn
