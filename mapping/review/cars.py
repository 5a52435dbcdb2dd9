"""One car as a person corrected it: which machine landmarks (and frames of them) it is made
of, and what a person said about it.

A car's box in a frame comes, in this order of precedence, from:

* its **pin** (a parked car whose box a person set): the same world box in every frame where
  it is in view;
* its **keyframes** (a moving car whose box a person set in some frames): in a keyframe that
  box; between two keyframes the box interpolated linearly in the world frame (position, and
  heading along the shorter arc about the car's up axis); outside them the machine's own;
* a **refit** (a parked landmark split in two): each part's fused box from its own
  observations;
* the machine's labels of its landmarks (after a merge, the more confident one of a frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mapping.review.corrections import WorldBox

__all__ = ["Car", "Part", "interpolate"]


@dataclass
class Part:
    """Frames ``first..last`` (inclusive) of machine landmark ``landmark`` belong to a car."""

    landmark: int
    first: float = -np.inf
    last: float = np.inf

    def holds(self, frame: int) -> bool:
        return self.first <= frame <= self.last


@dataclass
class Car:
    """A car some correction touched (cars no one touched are the machine's landmarks as they
    are and have no :class:`Car`).

    Attributes:
        id: the car's id (a machine landmark's, or one from ``HUMAN_ID_BASE`` on).
        parts: the machine landmarks' frames it is made of.
        human: a person made it (add, or the later part of a split).
        deleted: a person said it is no car.
        motion: "parked" or "moving" as a person said (None: the machine's motion test).
        pin: the world box of a parked car a person set.
        pin_frame: the frame it was set in.
        keyframes: frame → world box a person set, for a moving car.
        dims: (h, w, l) a person set (None: the machine's).
        refit: a split part's own fused box (parked landmarks only).
        first, last: the frames it can be labelled in (a split parts a car at a frame).
        span: (first, last) frames a person said the car is there in (trim; None: all).
        hidden: (first, last) frame ranges a person said it is not labelled in (hide).
        corrections: ids of the corrections behind it, in order.
    """

    id: int
    parts: list[Part] = field(default_factory=list)
    human: bool = False
    deleted: bool = False
    motion: str | None = None
    pin: WorldBox | None = None
    pin_frame: int | None = None
    keyframes: dict[int, WorldBox] = field(default_factory=dict)
    dims: np.ndarray | None = None
    refit: WorldBox | None = None
    first: float = -np.inf
    last: float = np.inf
    span: tuple[int, int] | None = None
    hidden: list[tuple[int, int]] = field(default_factory=list)
    corrections: list[str] = field(default_factory=list)

    def holds(self, frame: int) -> bool:
        if self.span is not None and not self.span[0] <= frame <= self.span[1]:
            return False
        if any(a <= frame <= b for a, b in self.hidden):
            return False
        return self.first <= frame <= self.last

    def world_box(self, frame: int) -> tuple[WorldBox, str] | None:
        """(box, origin) where a person's word places the car in ``frame`` ("human" or
        "interpolated"); None where the machine's labels stand."""
        if not self.holds(frame):
            return None
        if self.pin is not None and self.motion != "moving":
            return self._sized(self.pin), "human"
        if not self.keyframes:
            return None
        if frame in self.keyframes:
            return self._sized(self.keyframes[frame]), "human"
        keys = sorted(self.keyframes)
        if not keys[0] < frame < keys[-1]:
            return None
        k = int(np.searchsorted(keys, frame))
        a, b = keys[k - 1], keys[k]
        box = interpolate(self.keyframes[a], self.keyframes[b], (frame - a) / (b - a))
        return self._sized(box), "interpolated"

    def _sized(self, box: WorldBox) -> WorldBox:
        return box if self.dims is None else WorldBox(box.location, box.R, self.dims)


def interpolate(a: WorldBox, b: WorldBox, t: float) -> WorldBox:
    """The box a fraction ``t`` ∈ [0, 1] of the way from ``a`` to ``b``: position and size
    linearly, orientation along the shorter arc (for boxes that differ by a yaw, that is the
    yaw interpolated the short way round)."""
    rotations = Rotation.from_matrix(np.stack([a.R, b.R]))
    R = Slerp([0.0, 1.0], rotations)([t]).as_matrix()[0]
    return WorldBox((1 - t) * a.location + t * b.location, R, (1 - t) * a.dims + t * b.dims)
