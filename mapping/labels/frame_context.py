"""One frame as the label policy labels it: :class:`FrameContext`.

The frame's index and pose, the map revision the labels are computed at, what the map
measured of its drive at that revision (:class:`~mapping.labels.drive_calibration.Calibrations`)
and the score thresholds that follow from it: built once per frame by
:meth:`mapping.labels.labeling.FrameLabeler.context` and handed to every step, so that no step
keeps per-frame state of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.labels.drive_calibration import Calibrations
from mapping.labels.score_scale import Thresholds

__all__ = ["FrameContext"]


@dataclass(frozen=True)
class FrameContext:
    """One frame being labelled.

    Attributes:
        index: the frame (an added one).
        T_world_cam: (4, 4) its pose.
        cam_world: (3,) camera 2's centre in the world frame.
        revision: the map revision the labels are computed at.
        drive: the drive's calibrations at that revision.
        thresholds: the label policy's score thresholds at the drive's score scale.
    """

    index: int
    T_world_cam: np.ndarray
    cam_world: np.ndarray
    revision: int
    drive: Calibrations
    thresholds: Thresholds
