"""Labelling a drive from scratch by keyframes: what image-space and world-frame interpolation
need to label KITTI tracking cars to a given IoU, the baselines of the review-effort benchmark
(``bench/review_effort.py``; the reviewer it is compared with: :mod:`mapping.benchmark.reviewer`).

The ground truth is read as tracks (:func:`ground_truth_tracks`): every frame in which a car's
track has a box, its 2D box, its 3D box, and whether the frame is *scored* — in the set the
benchmark scores (:data:`mapping.evaluation.kitti_sets.ALL_IN_VIEW` by default: every car in
view). A keyframe is one box a labeller copies from the ground truth:

* **Image space** (:func:`image_keyframes`): a keyframe is the car's 2D box in one frame;
  between two keyframes each frame gets the 2D box interpolated linearly in the frame index.
* **World frame** (:func:`world_keyframes`): a keyframe is the car's 3D box in one frame, taken
  to the world through that frame's camera pose (the poses the map is given: the drive's
  ORB-SLAM3 trajectory); between two keyframes the box is interpolated in the world (bottom
  centre and size linearly, orientation along the shorter arc: exactly as the service
  interpolates a person's keyframes, :func:`mapping.review.cars.interpolate`) and projected
  into each frame through its pose.

Both greedy rules (:func:`greedy_keyframes`): keyframes at the first and the last scored frame
of the track, then, while some scored frame's box has IoU < ``min_iou`` with the ground
truth's 2D box, a keyframe at the worst of them. A frame that even its own keyframe cannot
bring to ``min_iou`` (a 3D box whose projection does not fit the annotated 2D box: under 1 %
of KITTI's cars, most of them cut by the image border) is *unreachable*: it asks for nothing
and takes no keyframe (in world frame only: an image keyframe is the 2D box itself), so the
world frame's first and last keyframes are at the first and last reachable scored frames. With ``start="one"`` (world frame, parked cars) the greedy starts from
the one keyframe that fits most scored frames, and a track's box stays as its nearest
keyframe's before the first and after the last: a parked car labelled as one world box.

What the labeller gets for free (generous to the baselines): which frames the car is in view
and scored in (labels are emitted in those frames only, so a from-scratch label is never a
false positive), and the ground truth's own boxes. :func:`cheapest_tracks` takes whole tracks
in the order of keyframes per scored frame until the drive's recall target is met.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mapping.contracts.detections import Detection
from mapping.evaluation.kitti_sets import ALL_IN_VIEW
from mapping.evaluation.metrics import Difficulty
from mapping.geometry.boxes import box_corners, clip_boxes, paired_iou, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.reprojection import truncation
from mapping.geometry.transforms import heading_of_axis, rot_y

__all__ = [
    "GroundTruthTrack",
    "KeyframePlan",
    "cheapest_tracks",
    "greedy_keyframes",
    "ground_truth_tracks",
    "image_keyframes",
    "interpolate_image_boxes",
    "interpolate_world_boxes",
    "project_world_boxes",
    "world_keyframes",
]


@dataclass(frozen=True, eq=False)
class GroundTruthTrack:
    """One ground-truth car over the frames in which the ground truth has it.

    Attributes:
        track_id: its KITTI track id.
        frames: (N,) frame indices, increasing.
        boxes: (N, 4) 2D boxes, pixels.
        scored: (N,) whether the frame's box is in the scored set.
        dims: (N, 3) (h, w, l) metres.
        location_cam: (N, 3) bottom centres in each frame's camera, metres.
        rotation_y: (N,) headings in each frame's camera, radians.
        moving: the track moves in the world (:func:`mapping.benchmark.relabel_benchmark.moving_tracks`).
    """

    track_id: int
    frames: np.ndarray
    boxes: np.ndarray
    scored: np.ndarray
    dims: np.ndarray
    location_cam: np.ndarray
    rotation_y: np.ndarray
    moving: bool

    @property
    def scored_frames(self) -> np.ndarray:
        """(S,) the frames whose box is scored."""
        return np.asarray(self.frames[self.scored])

    def index(self, frame: int) -> int:
        """The row of ``frame`` (which must be one of :attr:`frames`)."""
        i = int(np.searchsorted(self.frames, frame))
        if i >= len(self.frames) or self.frames[i] != frame:
            raise ValueError(f"frame {frame}: not a frame of track {self.track_id}")
        return i

    def world_boxes(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each frame's 3D box in the world through that frame's pose.

        Args:
            T_world_cam: (F, 4, 4) the drive's poses, indexed by frame.

        Returns:
            location_world (N, 3) and R_world_obj (N, 3, 3).
        """
        T = np.asarray(T_world_cam, dtype=np.float64)[self.frames]  # (N, 4, 4)
        loc = np.einsum("nij,nj->ni", T[:, :3, :3], self.location_cam) + T[:, :3, 3]
        R = T[:, :3, :3] @ rot_y(self.rotation_y)  # as mapping.geometry.boxes.box_to_world
        return loc, R


def ground_truth_tracks(
    labels: Mapping[int, Sequence[Detection]],
    moving: set[int] | frozenset[int] = frozenset(),
    difficulty: Difficulty = ALL_IN_VIEW.difficulty,
) -> list[GroundTruthTrack]:
    """The drive's cars as tracks (type "Car" with a track id), by track id.

    Args:
        labels: frame → KITTI tracking labels.
        moving: the track ids of moving cars.
        difficulty: which boxes are scored (:meth:`Difficulty.admits`, as the metrics count
            "care" ground truth).
    """
    rows: dict[int, list[tuple[int, Detection]]] = {}
    for frame in sorted(labels):
        for d in labels[frame]:
            if d.type == "Car" and d.track_id is not None:
                rows.setdefault(int(d.track_id), []).append((frame, d))
    tracks = []
    for track_id in sorted(rows):
        seen = rows[track_id]
        tracks.append(
            GroundTruthTrack(
                track_id=track_id,
                frames=np.array([f for f, _ in seen], dtype=np.int64),
                boxes=np.array([d.bbox for _, d in seen], dtype=np.float64).reshape(-1, 4),
                scored=np.array([difficulty.admits(d) for _, d in seen], dtype=bool),
                dims=np.array([d.dims for _, d in seen], dtype=np.float64).reshape(-1, 3),
                location_cam=np.array([d.location for _, d in seen], dtype=np.float64).reshape(
                    -1, 3
                ),
                rotation_y=np.array([d.rotation_y for _, d in seen], dtype=np.float64),
                moving=track_id in moving,
            )
        )
    return tracks


def project_world_boxes(
    camera: Camera,
    T_world_cam: np.ndarray,
    location_world: np.ndarray,
    R_world_obj: np.ndarray,
    dims: np.ndarray,
    min_depth: float = 0.0,
    max_depth: float = math.inf,
    max_truncated: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """N world boxes, each seen from its own pose: what
    :func:`mapping.geometry.reprojection.project_landmarks` gives box by box, in one call.

    Args:
        camera: camera 2 and its image size.
        T_world_cam: (N, 4, 4) the poses (or (4, 4): one pose for every box).
        location_world: (N, 3) bottom centres; R_world_obj: (N, 3, 3); dims: (N, 3).
        min_depth, max_depth: the box centre's depth in front of camera 2 must lie within.
        max_truncated: the largest share of the box's projection outside the image (KITTI's
            ``truncated``) of a visible box.

    Returns:
        boxes: (N, 4) clipped to the image (NaN where not visible); visible: (N,) bool.
    """
    loc = np.asarray(location_world, dtype=np.float64).reshape(-1, 3)
    n = len(loc)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape == (4, 4):
        T = np.broadcast_to(T, (n, 4, 4))
    if T.shape != (n, 4, 4):
        raise ValueError(f"T_world_cam: expected shape ({n}, 4, 4) or (4, 4), got {T.shape}")
    R = np.asarray(R_world_obj, dtype=np.float64).reshape(n, 3, 3)
    dims = np.asarray(dims, dtype=np.float64).reshape(n, 3)
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=bool)
    R_wc, t_wc = T[:, :3, :3], T[:, :3, 3]
    location_cam = np.einsum("nji,nj->ni", R_wc, loc - t_wc)  # R_wcᵀ (p − t)
    rotation_y = np.asarray(heading_of_axis(np.einsum("nji,nj->ni", R_wc, R[:, :, 0])))
    corners = box_corners(dims, location_cam, rotation_y)
    unclipped, valid = project_boxes(camera, corners, near=0.1, clip=False)
    boxes, valid = clip_boxes(camera, unclipped, valid)
    centre = location_cam - np.array([0.0, 0.5, 0.0]) * dims[:, :1]
    depth = centre @ camera.P[2, :3] + camera.P[2, 3]
    visible = valid & (depth >= min_depth) & (depth <= max_depth)
    if max_truncated < 1.0:
        shown = np.where(valid[:, None], boxes, 0.0)
        visible &= truncation(shown, np.where(valid[:, None], unclipped, 0.0)) <= max_truncated
    boxes[~visible] = np.nan
    return boxes, visible


def interpolate_image_boxes(
    key_frames: Sequence[int] | np.ndarray, key_boxes: np.ndarray, frames: np.ndarray
) -> np.ndarray:
    """2D boxes interpolated linearly in the frame index between keyframes (held at the
    nearest keyframe's outside them).

    Args:
        key_frames: (K ≥ 1,) increasing frame indices; key_boxes: (K, 4).
        frames: (N,) the frames to box.

    Returns:
        (N, 4).
    """
    keys = np.asarray(key_frames, dtype=np.float64)
    boxes = np.asarray(key_boxes, dtype=np.float64).reshape(-1, 4)
    if len(keys) == 0 or len(keys) != len(boxes):
        raise ValueError(f"key_boxes: expected ({len(keys)} ≥ 1, 4), got {boxes.shape}")
    f = np.asarray(frames, dtype=np.float64)
    return np.stack([np.interp(f, keys, boxes[:, c]) for c in range(4)], axis=1)


def interpolate_world_boxes(
    key_frames: Sequence[int] | np.ndarray,
    location_world: np.ndarray,
    R_world_obj: np.ndarray,
    dims: np.ndarray,
    frames: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World boxes interpolated between keyframes as the service interpolates a person's
    keyframes (:func:`mapping.review.cars.interpolate`: position and size linearly,
    orientation by slerp between consecutive keyframes), held at the nearest keyframe's
    outside them.

    Args:
        key_frames: (K ≥ 1,) increasing frame indices; location_world (K, 3),
            R_world_obj (K, 3, 3), dims (K, 3): the keyframes' boxes.
        frames: (N,) the frames to box.

    Returns:
        location_world (N, 3), R_world_obj (N, 3, 3), dims (N, 3).
    """
    keys = np.asarray(key_frames, dtype=np.float64)
    loc = np.asarray(location_world, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(R_world_obj, dtype=np.float64).reshape(-1, 3, 3)
    size = np.asarray(dims, dtype=np.float64).reshape(-1, 3)
    if len(keys) == 0 or not len(keys) == len(loc) == len(R) == len(size):
        raise ValueError("key_frames, location_world, R_world_obj, dims: expected K ≥ 1 of each")
    f = np.asarray(frames, dtype=np.float64)
    out_loc = np.stack([np.interp(f, keys, loc[:, c]) for c in range(3)], axis=1)
    out_dims = np.stack([np.interp(f, keys, size[:, c]) for c in range(3)], axis=1)
    if len(keys) == 1:
        return out_loc, np.broadcast_to(R[0], (len(f), 3, 3)).copy(), out_dims
    slerp = Slerp(keys, Rotation.from_matrix(R))
    out_R = slerp(np.clip(f, keys[0], keys[-1])).as_matrix().reshape(len(f), 3, 3)
    return out_loc, out_R, out_dims


@dataclass(frozen=True)
class KeyframePlan:
    """The keyframes one track needs.

    Attributes:
        keyframes: the frames given a keyframe, increasing.
        reached: scored frames at IoU ≥ min_iou with them.
        unreachable: scored frames that no keyframe of theirs brings to min_iou.
        scored: the track's scored frames.
    """

    keyframes: tuple[int, ...]
    reached: int
    unreachable: int
    scored: int

    @property
    def cost(self) -> int:
        return len(self.keyframes)


# fit(keyframe rows) → (S,) IoU of every scored frame with the boxes those keyframes give.
FitFunction = Callable[[list[int]], np.ndarray]


def greedy_keyframes(
    n_scored: int,
    fit: FitFunction,
    min_iou: float,
    start: Sequence[int] | None = None,
    reachable: np.ndarray | None = None,
) -> list[int]:
    """The greedy rule of the module docstring over one track's S scored frames.

    Args:
        n_scored: S.
        fit: keyframe rows (indices into the scored frames, increasing) → (S,) IoU of each
            scored frame.
        min_iou: the IoU every reachable scored frame must reach.
        start: the first keyframes (default: the first and the last scored frame).
        reachable: (S,) bool, the frames that must reach it (default: all).

    Returns:
        The keyframe rows, increasing (empty when S = 0).
    """
    if n_scored == 0:
        return []
    need = np.ones(n_scored, dtype=bool) if reachable is None else np.asarray(reachable, bool)
    keys = sorted(set(start if start is not None else (0, n_scored - 1)))
    while True:
        iou = fit(keys)
        short = need & (iou < min_iou)
        short[keys] = False  # a keyframe's own frame is as good as it gets
        if not short.any():
            return keys
        worst = int(np.argmin(np.where(short, iou, np.inf)))
        keys = sorted([*keys, worst])


def image_keyframes(track: GroundTruthTrack, min_iou: float = 0.7) -> KeyframePlan:
    """The image-space keyframes of ``track`` (see the module docstring)."""
    rows = np.flatnonzero(track.scored)
    frames, boxes = track.frames[rows], track.boxes[rows]

    def fit(keys: list[int]) -> np.ndarray:
        return paired_iou(interpolate_image_boxes(frames[keys], boxes[keys], frames), boxes)

    keys = greedy_keyframes(len(rows), fit, min_iou)
    reached = int(np.sum(fit(keys) >= min_iou)) if keys else 0
    return KeyframePlan(tuple(int(frames[k]) for k in keys), reached, 0, len(rows))


def world_keyframes(
    track: GroundTruthTrack,
    camera: Camera,
    T_world_cam: np.ndarray,
    min_iou: float = 0.7,
    start: Literal["ends", "one"] = "ends",
) -> KeyframePlan:
    """The world-frame keyframes of ``track`` (see the module docstring).

    Args:
        track: the ground-truth track.
        camera: camera 2.
        T_world_cam: (F, 4, 4) the drive's poses by frame (those the map is given).
        min_iou: the IoU every reachable scored frame must reach.
        start: "ends" (the first and the last scored frame) or "one" (the single keyframe
            that fits most scored frames: a parked car as one box).
    """
    rows = np.flatnonzero(track.scored)
    frames, boxes = track.frames[rows], track.boxes[rows]
    loc_all, R_all = track.world_boxes(T_world_cam)
    loc, R, dims = loc_all[rows], R_all[rows], track.dims[rows]
    T = np.asarray(T_world_cam, dtype=np.float64)[frames]

    def fit(keys: list[int]) -> np.ndarray:
        at = interpolate_world_boxes(frames[keys], loc[keys], R[keys], dims[keys], frames)
        projected, visible = project_world_boxes(camera, T, *at)
        return np.where(visible, paired_iou(np.nan_to_num(projected), boxes), 0.0)

    if len(rows) == 0:
        return KeyframePlan((), 0, 0, 0)
    own, visible = project_world_boxes(camera, T, loc, R, dims)
    reachable = visible & (paired_iou(np.nan_to_num(own), boxes) >= min_iou)
    ok = np.flatnonzero(reachable)
    if not len(ok):
        return KeyframePlan((), 0, len(rows), len(rows))
    first = [int(ok[0]), int(ok[-1])]
    if start == "one":
        candidates = [int(ok[i]) for i in _candidates(len(ok))]
        fits = [int(np.sum(reachable & (fit([k]) >= min_iou))) for k in candidates]
        first = [candidates[int(np.argmax(fits))]]
    keys = greedy_keyframes(len(rows), fit, min_iou, first, reachable)
    reached = int(np.sum(fit(keys) >= min_iou))
    unreachable = int(np.sum(~reachable))
    return KeyframePlan(tuple(int(frames[k]) for k in keys), reached, unreachable, len(rows))


def _candidates(n: int, most: int = 24) -> list[int]:
    """Up to ``most`` rows of ``n`` spread evenly (every row when n ≤ most)."""
    if n <= most:
        return list(range(n))
    return sorted({round(float(x)) for x in np.linspace(0, n - 1, most)})


def cheapest_tracks(
    plans: Sequence[KeyframePlan], scored_total: int, recall: float
) -> tuple[list[int], int]:
    """Whole tracks, fewest keyframes per reached scored frame first, until the drive's
    ``recall`` (reached / ``scored_total``) is met (or every track is taken).

    Returns:
        (the indices of the tracks taken, the scored frames they reach).
    """
    order = sorted(
        (i for i, p in enumerate(plans) if p.reached > 0),
        key=lambda i: (plans[i].cost / plans[i].reached, i),
    )
    taken, reached = [], 0
    for i in order:
        if reached >= recall * scored_total:
            break
        taken.append(i)
        reached += plans[i].reached
    return taken, reached
