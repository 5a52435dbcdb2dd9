"""What a synthetic street is made of: things with footprints and poses, light, the world.

Everything lives in the ground frame ``G`` of :mod:`trainer.synth.road` (y down, ground at
y = 0). Every object stands on a convex (rectangular) footprint; footprints never overlap, which
is what makes the renderer's painter's order correct (see :mod:`trainer.synth.render`). The
generator is :func:`trainer.synth.street.generate_world`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from mapping.geometry.transforms import rot_y
from trainer.synth.cars import CarShape
from trainer.synth.domains import DomainPreset
from trainer.synth.mesh import Mesh
from trainer.synth.road import Road, rotation_y_from_heading

__all__ = [
    "SIDEWALK_HEIGHT",
    "Lighting",
    "Motion",
    "Thing",
    "World",
    "footprints_overlap",
    "rect_footprint",
    "rect_footprints",
]

SIDEWALK_HEIGHT = 0.12  # kerb height, metres


@dataclass(frozen=True)
class Motion:
    """A car driving along a lane at constant speed: s(t) = s0 + speed · t at offset d."""

    s0: float
    d: float
    speed: float  # m/s, negative = against the road's direction


@dataclass
class Thing:
    """One object of the world.

    Attributes:
        kind: "car", "building", "tree", "pole", "sign", "hedge".
        make_mesh: builds its mesh (called lazily, once).
        position: (3,) bottom centre in the ground frame at t = 0.
        yaw: rotation_y in the ground frame at t = 0.
        half_extent: (2,) half length (x) and half width (z) of its footprint, metres.
        track_id: ≥ 0 for cars (unique in the world), −1 otherwise.
        shape: the car's shape (cars only).
        motion: the car's motion (moving cars only).
    """

    kind: str
    make_mesh: Callable[[], Mesh]
    position: np.ndarray
    yaw: float
    half_extent: np.ndarray
    track_id: int = -1
    shape: CarShape | None = None
    motion: Motion | None = None

    @cached_property
    def mesh(self) -> Mesh:
        return self.make_mesh()

    def pose_at(self, road: Road, t: float) -> tuple[np.ndarray, float]:
        """(position (3,), yaw) in the ground frame at time t seconds."""
        if self.motion is None:
            return self.position, self.yaw
        s = self.motion.s0 + self.motion.speed * t
        xz = road.point(s, self.motion.d)
        psi = road.heading(s) + (np.pi if self.motion.speed < 0 else 0.0)
        return np.array([xz[0], 0.0, xz[1]]), float(rotation_y_from_heading(psi))

    def is_on_road(self, road: Road, t: float) -> bool:
        if self.motion is None:
            return True
        return bool(road.contains(self.motion.s0 + self.motion.speed * t))


def rect_footprint(position: np.ndarray, yaw: float, half_extent: np.ndarray) -> np.ndarray:
    """(4, 2) ground-plane (x, z) corners of a rectangle of an object at a pose."""
    hx, hz = half_extent
    local = np.array([[hx, 0, hz], [hx, 0, -hz], [-hx, 0, -hz], [-hx, 0, hz]], dtype=float)
    world = local @ rot_y(yaw).T + np.asarray(position)
    return world[:, [0, 2]]


def rect_footprints(positions: np.ndarray, yaws: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Vectorised :func:`rect_footprint`: (n, 3), (n,), (n, 2) → (n, 4, 2)."""
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    hx = half[:, :1] * np.array([1.0, 1.0, -1.0, -1.0])
    hz = half[:, 1:] * np.array([1.0, -1.0, -1.0, 1.0])
    # rot_y(yaw) @ (hx, 0, hz): x' = c·hx + s·hz, z' = −s·hx + c·hz.
    x = c * hx + s * hz + positions[:, :1]
    z = -s * hx + c * hz + positions[:, 2:3]
    return np.stack([x, z], axis=-1)


def footprints_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Separating-axis test for convex polygons (n, 2), (m, 2) with a clearance margin."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(0) + margin < pb.min(0)) | (pb.max(0) + margin < pa.min(0))):
            return False
    return True


@dataclass(frozen=True)
class Lighting:
    """Light and camera response of one world.

    Attributes:
        sun: (3,) unit vector towards the sun in the ground frame (y down).
        sun_strength, ambient: diffuse and ambient shares.
        exposure: brightness multiplier.
        tint: (3,) BGR white balance factors (≤ 1).
        sky_zenith, sky_horizon: (3,) BGR sky colours.
        haze_distance: metres.
        noise_sigma: grey levels.
        blur_sigma: pixels at 1242 px image width.
        grain_sigma: grey levels of the coarse noise (0: none; see ``DomainPreset``).
    """

    sun: np.ndarray
    sun_strength: float
    ambient: float
    exposure: float
    tint: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    haze_distance: float
    noise_sigma: float
    blur_sigma: float
    grain_sigma: float = 0.0


@dataclass
class World:
    """A generated street."""

    domain: DomainPreset
    road: Road
    lighting: Lighting
    ground: list[Mesh]  # flat layers in the ground frame, drawn first, in order
    things: list[Thing] = field(default_factory=list)

    @property
    def cars(self) -> list[Thing]:
        return [t for t in self.things if t.kind == "car"]
