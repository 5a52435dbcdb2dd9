"""Rendering one view of a world: image, instance ids and KITTI labels.

Visibility is a painter's algorithm that is exact for this scene: the ground layers are drawn
first (they lie under everything); the objects standing on them (cars, buildings, trees, poles)
are vertical solids with disjoint convex footprints, so for any two of them a separating line
exists in the ground plane, and the one on the camera's side of that line is in front along
every ray that meets both (a ray from the camera crosses the line once). Pairs whose screen
boxes overlap are ordered that way and the order is completed by a topological sort (ties by
distance). Within an object, faces are back-face culled and drawn in the mesh's order
(see :mod:`trainer.synth.cars`).

One liberty: tree canopies overhang their trunk's footprint. They start above 2.3 m, higher than
any car roof (≤ 1.9 m) and the camera (≤ 1.75 m), so no ray from the camera meets a canopy and
a car in the wrong order; only canopy against building or pole can be misordered, rarely.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import cv2
import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import make_transform, rot_y
from trainer.synth.labels import CarView, LabelConfig, kitti_labels
from trainer.synth.mesh import Mesh
from trainer.synth.props import build_ground_quads
from trainer.synth.raster import View, draw_mesh
from trainer.synth.world import Thing, World, rect_footprint, rect_footprints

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


def _screen_boxes(view: View, footprints: np.ndarray, tops: np.ndarray) -> np.ndarray:
    """Conservative image boxes of prisms over footprints (n, k, 2) from y = 0 up to ``tops``.

    Returns:
        (n, 4) x1, y1, x2, y2; NaN where the prism is wholly behind the near plane or outside
        the image, ±inf where it straddles the near plane (it may cover anything).
    """
    n, k = footprints.shape[:2]
    pts = np.zeros((n, 2 * k, 3))
    pts[:, :k, 0] = pts[:, k:, 0] = footprints[..., 0]
    pts[:, :k, 2] = pts[:, k:, 2] = footprints[..., 1]
    pts[:, k:, 1] = -tops[:, None]
    T, cam = view.T_cam_world, view.camera
    M = cam.P[:, :3] @ T[:3, :3]  # world → homogeneous pixels
    h = pts @ M.T + (cam.P[:, :3] @ T[:3, 3] + cam.P[:, 3])
    w = h[..., 2]
    boxes = np.full((n, 4), np.nan)
    ahead = w.min(axis=1) > view.near
    uv = h[ahead, :, :2] / w[ahead, :, None]
    boxes[ahead] = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    straddles = ~ahead & (w.max(axis=1) > view.near)
    boxes[straddles] = [-np.inf, -np.inf, np.inf, np.inf]
    outside = (
        (boxes[:, 2] < 0)
        | (boxes[:, 0] > cam.width)
        | (boxes[:, 3] < 0)
        | (boxes[:, 1] > cam.height)
    )
    boxes[outside] = np.nan
    return boxes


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
    eye_xz = view.centre_world[[0, 2]]
    items = _things_in_view(world, t, view, max_distance)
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
    cars = _draw_things(view, items, order, image, ids)
    image = _postprocess(image, world, camera, rng)
    frame = Frame(image=image, instance_ids=ids, labels=[], T_world_cam=view.T_world_cam)
    frame.cars_world = {c.track_id: (c.position, c.yaw) for c in cars}
    frame.car_meshes = {it[0].track_id: it[0].mesh for it in items if it[0].kind == "car"}
    frame.labels, frame.visible_fraction = kitti_labels(view, cars, ids, labels)
    frame.silhouette_px = {c.track_id: c.silhouette_px for c in cars}
    return frame


def _things_in_view(world: World, t: float, view: View, max_distance: float) -> list[tuple]:
    """(thing, position, yaw, footprint, screen box) of the objects on the road at time t
    that are near enough and on screen."""
    eye_xz = view.centre_world[[0, 2]]
    things = [th for th in world.things if th.is_on_road(world.road, t)]
    poses = [th.pose_at(world.road, t) for th in things]
    positions = np.array([p for p, _ in poses]).reshape(-1, 3)
    yaws = np.array([y for _, y in poses])
    half = np.array([th.half_extent for th in things]).reshape(-1, 2)
    radius = np.linalg.norm(half, axis=1)
    limit = np.array([max_distance * (1.8 if th.kind == "building" else 1.0) for th in things])
    near_enough = np.linalg.norm(positions[:, [0, 2]] - eye_xz, axis=1) < limit + radius
    idx = np.nonzero(near_enough)[0]
    footprints = rect_footprints(positions[idx], yaws[idx], half[idx])
    tops = np.array([th.shape.dims[0] if th.shape is not None else 30.0 for th in things])[idx]
    boxes = _screen_boxes(view, footprints, tops - positions[idx, 1])
    seen = ~np.isnan(boxes[:, 0])
    return [
        (things[i], positions[i], float(yaws[i]), footprints[j], boxes[j])
        for j, i in enumerate(idx)
        if seen[j]
    ]


def _draw_things(view: View, items: list[tuple], order, image, ids) -> list[CarView]:
    """Draws ``items`` far to near (``order``) into ``image`` and ``ids``; returns each car's
    view (its screen box and silhouette in pixels)."""
    camera = view.camera
    cars: list[CarView] = []
    lod_px = 8.0 * camera.height / 375.0  # objects lower than this are drawn without decals
    for k in order:
        thing, position, yaw, _, box = items[k]
        T_world_obj = make_transform(rot_y(yaw), position)
        inst = thing.track_id + 1 if thing.kind == "car" else 0
        details = box[3] - box[1] > lod_px
        draw_mesh(view, thing.mesh, T_world_obj, image, ids, inst, details=details)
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
    return cars


def _postprocess(image: np.ndarray, world: World, camera: Camera, rng) -> np.ndarray:
    """Blur, coarse grain (domains that have it) and sensor noise."""
    sigma = world.lighting.blur_sigma * camera.width / 1242.0
    if sigma > 0.2:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    if world.lighting.grain_sigma > 0:
        # Gaussian noise in cells of 2 px at 1242 px width: the same grain after the network's
        # resize whatever the rendered size (per-pixel noise averages away when downscaled).
        cell = max(1.0, 2.0 * camera.width / 1242.0)
        shape = (int(np.ceil(camera.height / cell)), int(np.ceil(camera.width / cell)), 3)
        grain = rng.standard_normal(shape, dtype=np.float32) * np.float32(
            world.lighting.grain_sigma
        )
        grain = cv2.resize(grain, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
        image = np.clip(image.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    amp = round(world.lighting.noise_sigma * np.sqrt(3.0))
    if amp > 0:
        # Uniform noise n in [-amp, amp] from random bytes through a lookup table, added with
        # saturation as a positive and a negative part (exactly clip(x + n, 0, 255)).
        noise = rng.integers(0, 256, size=image.shape, dtype=np.uint8)
        n = (np.arange(256) * (2 * amp + 1) >> 8) - amp
        image = cv2.add(image, cv2.LUT(noise, np.maximum(n, 0).astype(np.uint8)))
        image = cv2.subtract(image, cv2.LUT(noise, np.maximum(-n, 0).astype(np.uint8)))
    return image
