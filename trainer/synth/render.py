"""Rendering one view of a world: image, instance ids and KITTI labels.

Visibility is a painter's algorithm that is exact for this scene: the ground layers are drawn
first (they lie under everything); the objects standing on them (cars, buildings, trees, poles)
are vertical solids with disjoint convex footprints, so for any two of them a separating line
exists in the ground plane, and the one on the camera's side of that line is in front along
every ray that meets both (a ray from the camera crosses the line once). Pairs whose screen
boxes overlap are ordered that way and the order is completed by a topological sort (ties by
distance). Within an object, faces are back-face culled and drawn in the mesh's order
(see :mod:`trainer.synth.cars`). Tree canopies overhang their trunk's footprint but start above
2.3 m, higher than any car roof and the camera, so they cannot be in front of or behind a car
along a ray that also meets the car... except through the trunk, which is in the footprint.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import cv2
import numpy as np

from mapping.detections import Detection
from mapping.geometry import Camera, make_transform, rot_y
from trainer.synth.labels import CarView, LabelConfig, kitti_labels
from trainer.synth.mesh import Mesh
from trainer.synth.props import build_ground_quads
from trainer.synth.raster import View, draw_mesh
from trainer.synth.world import Thing, World, rect_footprint

__all__ = ["Frame", "LabelConfig", "camera_pose", "painter_order", "render_view"]


@dataclass
class Frame:
    """One rendered view.

    Attributes:
        image: (H, W, 3) uint8 BGR.
        instance_ids: (H, W) int32: ``track_id + 1`` of the car seen at each pixel, 0 elsewhere.
        labels: KITTI labels (``Car`` and ``DontCare``), with ``track_id`` set.
        T_world_cam: (4, 4) pose of the reference camera in the world's ground frame.
        visible_fraction: track_id → visible share of the car's in-image silhouette.
        silhouette_px: track_id → pixels of the car's silhouette inside the image, unoccluded.
        cars_world: track_id → (position (3,), rotation_y) in the ground frame.
        car_meshes: track_id → the mesh drawn (object frame), for independent checks.
    """

    image: np.ndarray
    instance_ids: np.ndarray
    labels: list[Detection]
    T_world_cam: np.ndarray
    visible_fraction: dict[int, float] = field(default_factory=dict)
    silhouette_px: dict[int, int] = field(default_factory=dict)
    cars_world: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    car_meshes: dict[int, Mesh] = field(default_factory=dict)


def camera_pose(
    xz: np.ndarray, heading: float, height: float, pitch: float, roll: float = 0.0
) -> np.ndarray:
    """``T_world_cam`` of a camera at ground position (x, z), ``height`` m above the ground.

    Args:
        xz: (2,) position in the ground plane.
        heading: ground heading of the optical axis (see :mod:`trainer.synth.road`), radians.
        height: metres above the ground.
        pitch: radians, positive = looking down.
        roll: radians about the optical axis.
    """
    c, s = np.cos(pitch), np.sin(pitch)
    R_pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    cr, sr = np.cos(roll), np.sin(roll)
    R_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    R = rot_y(heading) @ R_pitch @ R_roll
    return make_transform(R, np.array([xz[0], -height, xz[1]]))


def _sky(view: View) -> np.ndarray:
    """Background: a vertical sky gradient down to the horizon row."""
    cam = view.camera
    ahead = view.T_world_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
    level = np.array([ahead[0], 0.0, ahead[2]])
    level /= np.linalg.norm(level)
    direction_cam = view.T_world_cam[:3, :3].T @ level
    v_h = cam.K[1, 1] * direction_cam[1] / direction_cam[2] + cam.K[1, 2]
    rows = np.arange(cam.height, dtype=np.float64)
    f = np.clip((v_h - rows) / max(v_h + 0.5 * cam.height, 1.0), 0.0, 1.0)[:, None] ** 0.7
    lt = view.lighting
    colours = (lt.sky_horizon * (1 - f) + lt.sky_zenith * f) * min(1.1, lt.exposure)
    colours = np.clip(colours, 0, 255).astype(np.uint8)
    image = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
    image[:] = colours[:, None, :]
    return image


def _screen_box(view: View, footprint: np.ndarray, top: float) -> np.ndarray | None:
    """Conservative image box (x1, y1, x2, y2) of a prism over a footprint, None if unseen."""
    pts = np.concatenate(
        [
            np.stack([footprint[:, 0], np.zeros(len(footprint)), footprint[:, 1]], 1),
            np.stack([footprint[:, 0], np.full(len(footprint), -top), footprint[:, 1]], 1),
        ]
    )
    T = view.T_cam_world
    cam = view.camera
    pc = pts @ T[:3, :3].T + T[:3, 3]
    h = pc @ cam.P[:, :3].T + cam.P[:, 3]
    w = h[:, 2]
    if w.max() <= view.near:
        return None
    if w.min() <= view.near:  # straddles the camera: treat as covering the whole image
        return np.array([-np.inf, -np.inf, np.inf, np.inf])
    uv = h[:, :2] / w[:, None]
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    if box[2] < 0 or box[0] > cam.width or box[3] < 0 or box[1] > cam.height:
        return None
    return box


def _in_front(a: np.ndarray, b: np.ndarray, eye_xz: np.ndarray) -> np.ndarray:
    """For pairs of convex footprints a, b (P, k, 2): +1 if a is in front of b seen from
    eye_xz, −1 if behind, 0 if no separating edge axis exists (they overlap)."""
    if len(a) == 0:
        return np.zeros(0, dtype=int)
    edges = np.concatenate([np.roll(a, -1, axis=1) - a, np.roll(b, -1, axis=1) - b], axis=1)
    normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (P, 2k, 2)
    pa = np.einsum("pvk,pak->pva", a, normals)  # (P, k, 2k)
    pb = np.einsum("pvk,pak->pva", b, normals)
    pe = normals @ eye_xz  # (P, 2k)
    amin, amax, bmin, bmax = pa.min(1), pa.max(1), pb.min(1), pb.max(1)
    sep_ab, sep_ba = amax < bmin, bmax < amin  # a on the low side / on the high side
    separated = sep_ab | sep_ba
    k = np.argmax(separated, axis=1)
    rows = np.arange(len(a))
    ab = sep_ab[rows, k]
    mid = np.where(ab, amax[rows, k] + bmin[rows, k], bmax[rows, k] + amin[rows, k]) / 2
    eye_low = pe[rows, k] < mid
    rel = np.where(ab == eye_low, 1, -1)
    rel[~separated.any(axis=1)] = 0
    return rel


def painter_order(footprints: list[np.ndarray], boxes: np.ndarray, eye_xz: np.ndarray) -> list[int]:
    """Back-to-front order of objects with disjoint convex footprints.

    Args:
        footprints: n convex polygons (k, 2) in the ground plane, all with the same k.
        boxes: (n, 4) screen boxes; only overlapping pairs are constrained.
        eye_xz: (2,) camera position in the ground plane.

    Returns:
        Object indices, farthest first.
    """
    n = len(footprints)
    if n == 0:
        return []
    dist = np.array([np.linalg.norm(f.mean(axis=0) - eye_xz) for f in footprints])
    overlap = (
        (boxes[:, None, 0] < boxes[None, :, 2])
        & (boxes[None, :, 0] < boxes[:, None, 2])
        & (boxes[:, None, 1] < boxes[None, :, 3])
        & (boxes[None, :, 1] < boxes[:, None, 3])
    )
    behind_of: list[list[int]] = [[] for _ in range(n)]  # j in behind_of[i]: draw i before j
    indegree = np.zeros(n, dtype=int)
    pi, pj = np.nonzero(np.triu(overlap, 1))
    polys = np.asarray(footprints)
    rel = _in_front(polys[pi], polys[pj], eye_xz)
    rel = np.where(rel == 0, np.where(dist[pi] < dist[pj], 1, -1), rel)
    for i, j, r in zip(pi.tolist(), pj.tolist(), rel.tolist(), strict=True):
        back, fore = (j, i) if r > 0 else (i, j)
        behind_of[back].append(fore)
        indegree[fore] += 1
    heap = [(-dist[i], i) for i in range(n) if indegree[i] == 0]
    heapq.heapify(heap)
    order = []
    while heap:
        _, i = heapq.heappop(heap)
        order.append(i)
        for j in behind_of[i]:
            indegree[j] -= 1
            if indegree[j] == 0:
                heapq.heappush(heap, (-dist[j], j))
    if len(order) < n:  # a cycle (cannot happen for disjoint convex footprints): distance order
        rest = sorted(set(range(n)) - set(order), key=lambda k: -dist[k])
        order += rest
    return order


def _thing_height(thing: Thing) -> float:
    if thing.shape is not None:
        return thing.shape.dims[0]
    return float(-thing.mesh.vertices[:, 1].min() - thing.position[1])


def render_view(
    world: World,
    t: float,
    T_world_cam: np.ndarray,
    camera: Camera,
    rng: np.random.Generator,
    labels: LabelConfig | None = None,
    near: float = 0.3,
    max_distance: float = 160.0,
) -> Frame:
    """Renders the world at time t seen from ``T_world_cam``.

    Args:
        world: the world.
        t: time in seconds (moves the moving cars).
        T_world_cam: (4, 4) pose of the reference camera in the ground frame.
        camera: intrinsics and image size.
        rng: sensor noise.
        labels: label rules (default :class:`LabelConfig`).
        near: near plane, metres.
        max_distance: objects farther than this are not drawn (buildings: 1.8×).

    Returns:
        The :class:`Frame`.
    """
    labels = labels or LabelConfig()
    view = View(camera, np.asarray(T_world_cam, dtype=np.float64), world.lighting, near)
    image = _sky(view)
    ids = np.zeros((camera.height, camera.width), dtype=np.int32)
    identity = np.eye(4)
    for layer in world.ground:
        draw_mesh(view, layer, identity, image, None, max_distance=2.0 * max_distance)
    eye = view.centre_world
    eye_xz = eye[[0, 2]]

    # Objects in view, with their poses at time t.
    items = []
    for thing in world.things:
        if not thing.is_on_road(world.road, t):
            continue
        position, yaw = thing.pose_at(world.road, t)
        limit = max_distance * (1.8 if thing.kind == "building" else 1.0)
        if np.linalg.norm(position[[0, 2]] - eye_xz) > limit + np.linalg.norm(thing.half_extent):
            continue
        footprint = rect_footprint(position, yaw, thing.half_extent)
        top = (thing.shape.dims[0] if thing.shape is not None else 30.0) - position[1]
        box = _screen_box(view, footprint, top)
        if box is None:
            continue
        items.append((thing, position, yaw, footprint, box))
    # Ground shadows under cars.
    shadows = [
        rect_footprint(p, y, th.half_extent + 0.12) for th, p, y, _, _ in items if th.kind == "car"
    ]
    if shadows:
        shade_colour = np.asarray(world.domain.road_colour, float) * 0.35
        mesh = build_ground_quads(np.array(shadows), np.tile(shade_colour, (len(shadows), 1)), 0.0)
        draw_mesh(view, mesh, identity, image, None)
    order = painter_order(
        [it[3] for it in items], np.array([it[4] for it in items]).reshape(-1, 4), eye_xz
    )
    cars: list[CarView] = []
    for k in order:
        thing, position, yaw, _, box = items[k]
        T_world_obj = make_transform(rot_y(yaw), position)
        inst = thing.track_id + 1 if thing.kind == "car" else 0
        draw_mesh(view, thing.mesh, T_world_obj, image, ids, inst)
        if thing.kind == "car":
            x0, y0 = (
                max(int(np.floor(max(box[0], -1.0))), 0),
                max(int(np.floor(max(box[1], -1.0))), 0),
            )
            x1 = min(int(np.ceil(min(box[2], camera.width))) + 1, camera.width)
            y1 = min(int(np.ceil(min(box[3], camera.height))) + 1, camera.height)
            silhouette = int(np.count_nonzero(ids[y0:y1, x0:x1] == inst))
            cars.append(
                CarView(
                    thing.track_id, thing.shape.dims, position, yaw, (x0, y0, x1, y1), silhouette
                )
            )

    image = _postprocess(image, world, camera, rng)
    frame = Frame(image=image, instance_ids=ids, labels=[], T_world_cam=view.T_world_cam)
    frame.cars_world = {c.track_id: (c.position, c.yaw) for c in cars}
    frame.car_meshes = {t.track_id: t.mesh for t, *_ in items if t.kind == "car"}
    frame.labels, frame.visible_fraction = kitti_labels(view, cars, ids, labels)
    frame.silhouette_px = {c.track_id: c.silhouette_px for c in cars}
    return frame


def _postprocess(image: np.ndarray, world: World, camera: Camera, rng) -> np.ndarray:
    """Mild blur and sensor noise."""
    sigma = world.lighting.blur_sigma * camera.width / 1242.0
    if sigma > 0.2:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    amp = round(world.lighting.noise_sigma * np.sqrt(3.0))
    if amp > 0:
        # Uniform noise n in [-amp, amp] from random bytes through a lookup table, added with
        # saturation as a positive and a negative part (exactly clip(x + n, 0, 255)).
        noise = rng.integers(0, 256, size=image.shape, dtype=np.uint8)
        n = (np.arange(256) * (2 * amp + 1) >> 8) - amp
        image = cv2.add(image, cv2.LUT(noise, np.maximum(n, 0).astype(np.uint8)))
        image = cv2.subtract(image, cv2.LUT(noise, np.maximum(-n, 0).astype(np.uint8)))
    return image
