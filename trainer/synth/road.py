"""The road: a smooth centreline of straights and arcs, and its cross-section.

The world lives in a ground frame ``G`` with KITTI camera axes at ground level: x right, y down
(the ground is the plane y = 0, "up" is −y), z forward. Positions on the ground are written as
(x, z) pairs. A road point is addressed by its arc length ``s`` along the centreline and its
lateral offset ``d`` (positive = right of the direction of travel).

Headings ``psi`` are measured in the ground plane so that the direction of travel is
(sin psi, cos psi) in (x, z) and the right-hand normal is (cos psi, −sin psi). An object whose
length axis points along heading ``psi`` has KITTI ``rotation_y = atan2(−cos psi, sin psi)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Road", "rotation_y_from_heading", "sample_road"]


def rotation_y_from_heading(psi: np.ndarray | float) -> np.ndarray | float:
    """KITTI ``rotation_y`` (about the y axis) of an object pointing along ground heading psi."""
    return np.arctan2(-np.cos(psi), np.sin(psi))


@dataclass(frozen=True)
class Road:
    """A sampled centreline and the road's cross-section.

    Attributes:
        s: (N,) arc length of the samples, metres, evenly spaced by ``ds``.
        xz: (N, 2) centreline positions in the ground frame.
        psi: (N,) headings (continuous, not wrapped).
        lanes: lanes per direction.
        lane_width: metres.
        parking_right, parking_left: width of the parking strip on each side (0 = none).
        sidewalk_right, sidewalk_left: sidewalk widths.
    """

    s: np.ndarray
    xz: np.ndarray
    psi: np.ndarray
    lanes: int
    lane_width: float
    parking_right: float
    parking_left: float
    sidewalk_right: float
    sidewalk_left: float
    # Plain-float copies of s, xz and psi for the scalar fast path (set in __post_init__).
    _s0: float = field(init=False, repr=False, compare=False)
    _ds: float = field(init=False, repr=False, compare=False)
    _n: int = field(init=False, repr=False, compare=False)
    _x: list[float] = field(init=False, repr=False, compare=False)
    _z: list[float] = field(init=False, repr=False, compare=False)
    _psi: list[float] = field(init=False, repr=False, compare=False)

    @property
    def ds(self) -> float:
        return float(self.s[1] - self.s[0])

    def edge(self, side: int) -> float:
        """Lateral offset of the kerb on ``side`` (+1 right, −1 left), signed."""
        park = self.parking_right if side > 0 else self.parking_left
        return side * (self.lanes * self.lane_width + park)

    def sidewalk(self, side: int) -> float:
        return self.sidewalk_right if side > 0 else self.sidewalk_left

    def _interp_scalar(self, s: float) -> tuple[float, float, float]:
        f = min(max((s - self._s0) / self._ds, 0.0), self._n - 1.000001)
        i = int(f)
        t = f - i
        x = self._x[i] * (1 - t) + self._x[i + 1] * t
        z = self._z[i] * (1 - t) + self._z[i + 1] * t
        return x, z, self._psi[i] * (1 - t) + self._psi[i + 1] * t

    def __post_init__(self) -> None:
        # Plain-float copies for the scalar fast path (world generation calls it thousands of
        # times per street).
        object.__setattr__(self, "_s0", float(self.s[0]))
        object.__setattr__(self, "_ds", float(self.s[1] - self.s[0]))
        object.__setattr__(self, "_n", len(self.s))
        object.__setattr__(self, "_x", self.xz[:, 0].tolist())
        object.__setattr__(self, "_z", self.xz[:, 1].tolist())
        object.__setattr__(self, "_psi", self.psi.tolist())

    def _interp(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray | float]:
        if isinstance(s, float | int | np.floating):
            x, z, psi = self._interp_scalar(float(s))
            return np.array([x, z]), np.float64(psi)
        s = np.asarray(s, dtype=np.float64)
        f = np.clip((s - self.s[0]) / self.ds, 0.0, len(self.s) - 1.000001)
        i = np.floor(f).astype(int)
        t = f - i
        xz = self.xz[i] * (1 - t)[..., None] + self.xz[i + 1] * t[..., None]
        psi = self.psi[i] * (1 - t) + self.psi[i + 1] * t
        return xz, psi

    def heading(self, s: np.ndarray | float) -> np.ndarray | float:
        """Heading (...,) at arc length s (...,)."""
        return self._interp(s)[1]

    def point(self, s: np.ndarray | float, d: np.ndarray | float) -> np.ndarray:
        """Ground positions (..., 2) (x, z) of road coordinates (s, d)."""
        if isinstance(s, float | int | np.floating) and isinstance(d, float | int | np.floating):
            x, z, heading = self._interp_scalar(float(s))
            c, sn = math.cos(heading), math.sin(heading)
            return np.array([x + d * c, z - d * sn])
        xz, psi = self._interp(s)
        offset = np.asarray(d, dtype=np.float64)
        right = np.stack([np.cos(psi), -np.sin(psi)], axis=-1)
        return xz + offset[..., None] * right

    def contains(self, s: np.ndarray | float) -> np.ndarray:
        s = np.asarray(s)
        return (s >= self.s[0]) & (s <= self.s[-1])

    def lateral_offset(self, points_xz: np.ndarray) -> np.ndarray:
        """Signed distance (M,) of ground points (M, 2) from the centreline (nearest sample)."""
        points_xz = np.asarray(points_xz, dtype=np.float64).reshape(-1, 2)
        diff = points_xz[:, None, :] - self.xz[None, :, :]  # (M, N, 2)
        nearest = np.argmin(np.einsum("mnk,mnk->mn", diff, diff), axis=1)
        psi = self.psi[nearest]
        right = np.stack([np.cos(psi), -np.sin(psi)], axis=-1)
        return np.einsum("mk,mk->m", points_xz - self.xz[nearest], right)


def sample_road(
    rng: np.random.Generator,
    s_start: float,
    s_end: float,
    lanes: int,
    lane_width: float,
    parking_right: float,
    parking_left: float,
    sidewalk_right: float,
    sidewalk_left: float,
    curvy: float = 0.5,
    ds: float = 1.0,
) -> Road:
    """A random centreline through the origin (s = 0 at (0, 0), heading 0).

    Straights of 30–120 m alternate with arcs of radius 45–250 m turning 10–80°; ``curvy`` is
    the probability that a segment is an arc.
    """
    n_before = int(np.ceil(-s_start / ds)) if s_start < 0 else 0
    s = np.arange(-n_before, int(np.ceil(s_end / ds)) + 1) * ds
    curvature = np.zeros_like(s)
    pos = 0.0
    while pos < s[-1]:
        if rng.random() < curvy:
            radius = rng.uniform(45.0, 250.0)
            angle = np.deg2rad(rng.uniform(10.0, 80.0))
            length = radius * angle
            curvature[(s >= pos) & (s < pos + length)] = rng.choice([-1.0, 1.0]) / radius
        else:
            length = rng.uniform(30.0, 120.0)
        pos += length
    # Heading: integrate curvature from s = 0 in both directions (positive κ turns right).
    zero = n_before
    psi = np.zeros_like(s)
    psi[zero + 1 :] = np.cumsum(curvature[zero:-1]) * ds
    psi[:zero] = -np.cumsum(curvature[zero - 1 :: -1][:zero])[::-1] * ds if zero else psi[:zero]
    mid = 0.5 * (psi[1:] + psi[:-1])
    step = np.stack([np.sin(mid), np.cos(mid)], axis=-1) * ds
    xz = np.zeros((len(s), 2))
    xz[zero + 1 :] = np.cumsum(step[zero:], axis=0)
    if zero:
        xz[:zero] = -np.cumsum(step[zero - 1 :: -1], axis=0)[::-1]
    return Road(
        s=s,
        xz=xz,
        psi=psi,
        lanes=lanes,
        lane_width=lane_width,
        parking_right=parking_right,
        parking_left=parking_left,
        sidewalk_right=sidewalk_right,
        sidewalk_left=sidewalk_left,
    )
