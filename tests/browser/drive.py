"""Synthetic drives for the review page's tests: a camera on a gently curving road past parked
cars, a car that drives ahead of it, and a false car (a static object the detector keeps
reading as a car); detections are the projected ground truth, posted as precomputed
detections, so no model runs. Images (optional) are flat renders of the cars' 3D boxes, enough
for the page's crops to show something. Also: such a drive uploaded to the service, and its
labels read back (by frame, by car, in the world)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import cv2
import httpx
import numpy as np

from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import make_transform

WIDTH, HEIGHT = 480, 160
K = [240.0, 0.0, 240.0, 0.0, 240.0, 80.0, 0.0, 0.0, 1.0]
CAMERA_HEIGHT = 1.65  # metres: the ground plane is y = 1.65 in the camera frame (KITTI)
DIMS = (1.5, 1.6, 3.9)  # h, w, l metres


@dataclass(frozen=True)
class Car:
    """A car in the world frame (bottom centre), parked or driving at ``speed`` metres a frame
    along its heading."""

    name: str
    location_world: tuple[float, float, float]
    yaw_world: float  # rotation about the world y axis (KITTI rotation_y of the first camera)
    speed: float = 0.0
    detected: bool = True  # False: the detector never sees it (a missed car)
    frames: tuple[int, int] | None = None  # detected only in these frames (inclusive)
    dims: tuple[float, float, float] = DIMS

    def at(self, k: int) -> np.ndarray:
        """(3,) its location in the world at frame ``k``."""
        forward = np.array([np.cos(self.yaw_world), 0.0, -np.sin(self.yaw_world)])
        return np.asarray(self.location_world) + self.speed * k * forward


@dataclass
class Drive:
    camera: Camera
    cars: list[Car]
    poses: list[np.ndarray] = field(default_factory=list)  # T_world_cam, (4, 4)
    detections: list[list[dict]] = field(default_factory=list)  # DetectionWire JSON per frame
    images: list[bytes | None] = field(default_factory=list)


def road_pose(k: int, step: float = 1.0, turn: float = 0.004) -> np.ndarray:
    """T_world_cam of frame ``k``: ``step`` metres a frame along a road that turns ``turn``
    radians a frame (the world is the first camera's frame)."""
    yaw = turn * k
    # integrate the heading: position after k steps of length `step`
    heading = turn * np.arange(k)
    x = float(np.sum(step * np.sin(heading)))
    z = float(np.sum(step * np.cos(heading)))
    c, s = np.cos(yaw), np.sin(yaw)
    R_world_cam = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return make_transform(R_world_cam, np.array([x, 0.0, z]))


def yaw_of(R_world_cam: np.ndarray) -> float:
    """The rotation about y of a camera pose (inverse of :func:`road_pose`'s R)."""
    return float(np.arctan2(R_world_cam[0, 2], R_world_cam[0, 0]))


def make_drive(
    cars: list[Car],
    n_frames: int,
    step: float = 1.0,
    turn: float = 0.004,
    images: bool = True,
    without_image: frozenset[int] = frozenset(),
) -> Drive:
    """The drive past ``cars``; frames in ``without_image`` (or all, without ``images``)
    come without an image."""
    camera = Camera.from_K(np.array(K), WIDTH, HEIGHT)
    drive = Drive(camera, cars)
    for k in range(n_frames):
        T_world_cam = road_pose(k, step, turn)
        T_cam_world = np.linalg.inv(T_world_cam)
        cam_yaw = yaw_of(T_world_cam[:3, :3])
        dets, boxes_drawn = [], []
        for number, car in enumerate(cars):
            loc = T_cam_world[:3, :3] @ car.at(k) + T_cam_world[:3, 3]
            if not 3.0 < loc[2] < 60.0:
                continue
            rotation_y = float(np.arctan2(np.sin(car.yaw_world - cam_yaw),
                                          np.cos(car.yaw_world - cam_yaw)))  # fmt: skip
            corners = box_corners(np.array(car.dims), loc, rotation_y)
            box, valid = project_boxes(camera, corners[None])
            if not valid[0] or box[0, 2] - box[0, 0] < 4:
                continue
            boxes_drawn.append((float(loc[2]), number, corners))
            seen = car.detected and (car.frames is None or car.frames[0] <= k <= car.frames[1])
            if seen:
                dets.append(
                    {
                        "alpha": float(rotation_y - np.arctan2(loc[0], loc[2])),
                        "bbox": [float(v) for v in box[0]],
                        "dims": list(car.dims),
                        "location": [float(v) for v in loc],
                        "rotation_y": rotation_y,
                        "score": 0.95,
                    }
                )
        drive.poses.append(T_world_cam)
        drive.detections.append(dets)
        drive.images.append(
            render(camera, boxes_drawn) if images and k not in without_image else None
        )
    return drive


def render(camera: Camera, boxes: list[tuple[float, int, np.ndarray]]) -> bytes:
    """A PNG: sky, road, and each car's box (depth, car number, (8, 3) corners) filled, far
    to near, in the car's colour."""
    image = np.full((camera.height, camera.width, 3), (200, 180, 150), np.uint8)
    image[int(camera.K[1, 2]) :] = (90, 90, 90)
    palette = [(40, 40, 200), (200, 60, 40), (40, 160, 40), (0, 180, 220), (160, 40, 160)]
    for _, number, corners in sorted(boxes, key=lambda b: -b[0]):
        homog = np.c_[corners, np.ones(8)] @ camera.P.T
        uv = (homog[:, :2] / homog[:, 2:3]).astype(np.int32)
        colour = palette[number % len(palette)]
        hull = cv2.convexHull(uv)
        cv2.fillConvexPoly(image, hull, colour)
        cv2.polylines(image, [hull], True, (20, 20, 20), 1)
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def upload(client: httpx.Client, drive: Drive, name: str, batch: int = 64) -> str:
    """Creates a session for ``drive`` and posts its frames in batches; the session id."""
    created = client.post("/v1/sessions", json={"name": name, "camera": {
        "K": K, "width": WIDTH, "height": HEIGHT}})  # fmt: skip
    created.raise_for_status()
    session = created.json()["id"]
    for first in range(0, len(drive.poses), batch):
        last = min(first + batch, len(drive.poses))
        metas, images = [], []
        for k in range(first, last):
            metas.append({"index": k, "timestamp": 0.1 * k,
                          "T_world_cam": drive.poses[k].ravel().tolist(),
                          "detections": drive.detections[k]})  # fmt: skip
            image = drive.images[k]
            if image is not None:
                images.append((f"frames[{k - first}].image", (f"{k}.png", image, "image/png")))
        files = [("meta", (None, json.dumps({"frames": metas}), "application/json")), *images]
        answer = client.post(
            f"/v1/sessions/{session}/frames/batch", params={"count": last - first}, files=files
        )
        answer.raise_for_status()
    return session


def served_labels(api, session: str) -> dict[int, list[dict]]:
    body = api.get(f"/v1/sessions/{session}/labels").json()
    return {frame["index"]: frame["labels"] for frame in body["frames"]}


def frames_of(labels: dict[int, list[dict]], car: int) -> list[int]:
    return sorted(k for k, frame in labels.items() if any(lab["track_id"] == car for lab in frame))


def label_of(labels: dict[int, list[dict]], k: int, car: int) -> dict:
    return next(lab for lab in labels[k] if lab["track_id"] == car)


def to_world(drive: Drive, k: int, location) -> np.ndarray:
    T_world_cam = drive.poses[k]
    return T_world_cam[:3, :3] @ np.asarray(location) + T_world_cam[:3, 3]


def car_id(api, session: str, drive: Drive, car: Car, frame: int = 0) -> int:
    """The service's id of ``car``: the label of frame ``frame`` nearest its place there."""
    labels = served_labels(api, session)[frame]
    where = car.at(frame)
    gaps = [np.hypot(*(to_world(drive, frame, lab["location"]) - where)[[0, 2]]) for lab in labels]
    best = int(np.argmin(gaps))
    assert gaps[best] < 1.5, (car.name, gaps)
    return labels[best]["track_id"]
