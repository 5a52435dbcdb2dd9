"""World-fixed decoys: static non-cars that a simulated detector keeps reading as cars.

A real detector has recurring confusions that stay put in the world: a kiosk, a hedge, a
car-shaped bin, a parked trailer seen end-on. Unlike :mod:`mapping.benchmark.simulate`'s false
positives, which come and go or stay fixed in the image, such an object is seen again from
every view while it is in sight, at a consistent place, and so looks to the map exactly like
a parked car that the detector sees badly. Only the scores tell them apart, which is what the
map's confirmation score is for (:mod:`mapping.labels.confirmation`).

:class:`Decoys` places one decoy every ``spacing`` metres of the camera's travel, to one side
of the road ahead, with a car's size and a random heading. In each frame, a decoy in view is
handed to :meth:`mapping.benchmark.simulate.SimulatedDetector.detect_decoys`: it is detected like a car
at the same place, ``rate`` times as often, at ``score`` times the score, and carries no
ground-truth track, so every label of one is a false positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.contracts.detections import Detection, seen_box
from mapping.geometry.boxes import box_from_world
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import rot_y

__all__ = ["DECOY_DIMS", "Decoys"]

DECOY_DIMS = (1.5, 1.6, 3.9)  # height, width, length (m): what the detector takes it for


@dataclass(frozen=True)
class Decoys:
    """Where decoys stand and how the detector reads them (see the module docstring).

    Attributes:
        spacing: metres of camera travel between two decoys.
        lateral: metres to the side of the camera (either side), low and high.
        ahead: metres ahead of the camera, 10 frames after the spacing was reached.
        rate: detection probability relative to a car at the same place.
        score: factor on the score a car there would get.
        max_depth: metres: farther decoys are not seen.
    """

    spacing: float = 40.0
    lateral: tuple[float, float] = (4.0, 10.0)
    ahead: tuple[float, float] = (20.0, 40.0)
    rate: float = 0.6
    score: float = 0.6
    max_depth: float = 60.0

    def place(self, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(D, 4): each decoy's world position (x, y, z) and heading (rotation_y, radians).

        Args:
            T_world_cam: (N, 4, 4) the drive's camera poses, in order.
            rng: the generator the places are drawn from.
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        out = []
        travelled = 0.0
        for k in range(1, len(T)):
            travelled += float(np.linalg.norm(T[k, :3, 3] - T[k - 1, :3, 3]))
            if travelled < self.spacing:
                continue
            travelled = 0.0
            side = float(rng.choice([-1.0, 1.0]) * rng.uniform(*self.lateral))
            ahead = float(rng.uniform(*self.ahead))
            X = T[min(k + 10, len(T) - 1)] @ np.array([side, 1.65, ahead, 1.0])  # on the ground
            out.append([*X[:3], float(rng.uniform(-np.pi, np.pi))])
        return np.array(out, dtype=np.float64).reshape(-1, 4)

    def in_view(
        self, camera: Camera, T_world_cam: np.ndarray, placed: np.ndarray
    ) -> list[Detection]:
        """The decoys of ``placed`` in view of one frame, as the objects the detector sees
        (camera frame, unoccluded, untruncated; ``track_id`` is the decoy's index)."""
        out = []
        for i, (*X, yaw) in enumerate(placed):
            loc, ry = box_from_world(T_world_cam, np.array(X), rot_y(yaw))
            ry = float(ry)
            if not 3.0 <= loc[2] <= self.max_depth:
                continue
            d = seen_box(camera, DECOY_DIMS, loc, ry, truncated=0.0, occluded=0, track_id=i)
            if d is not None:
                out.append(d)
        return out
