"""The Python API of the synthetic world: single labeled frames and drives through a street.

* :func:`render_frame` — one random street, one random camera: ``(image_bgr, labels)``
  (for rendering on the fly: call it with ``frame_seed(S, i)`` for frame i of stream S).
* :func:`render_dataset_frame` — frame ``i`` of the dataset :func:`write_dataset` writes
  (four views per street, so a street's generation is shared).
* :func:`simulate_drive` — a street and a smooth camera trajectory through it (with turns,
  speed changes and suspension motion); :func:`render_drive_frame` renders frame ``k``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from trainer.synth.domains import DomainPreset, get_domain
from trainer.synth.render import Frame, LabelConfig, camera_pose, render_view
from trainer.synth.street import generate_world
from trainer.synth.world import World

__all__ = [
    "KITTI_P2",
    "Drive",
    "frame_seed",
    "kitti_camera",
    "render_dataset_frame",
    "render_drive_frame",
    "render_frame",
    "render_labeled_frame",
    "simulate_drive",
]

# KITTI's camera-2 projection (object benchmark, 1242×375 images).
KITTI_P2 = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)
KITTI_SIZE = (1242, 375)


def kitti_camera(width: int = 1242, height: int = 375) -> Camera:
    """KITTI's camera 2, scaled to ``width`` × ``height`` (each axis scaled separately)."""
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}×{height}")
    cam = Camera(KITTI_P2, *KITTI_SIZE)
    if (width, height) == KITTI_SIZE:
        return cam
    scaled = cam.scaled(width / KITTI_SIZE[0], height / KITTI_SIZE[1])
    return Camera(scaled.P, width, height)


def _domain_key(domain: DomainPreset) -> int:
    return zlib.crc32(domain.name.encode("utf-8"))


def frame_seed(seed: int, index: int, stream: int = 0) -> list[int]:
    """Entropy of frame ``index`` of a dataset with ``seed`` (independent of worker count)."""
    return [int(seed), int(stream), int(index)]


def _rng(domain: DomainPreset, seed) -> np.random.Generator:
    entropy = list(seed) if isinstance(seed, (list, tuple)) else [int(seed)]
    return np.random.default_rng([_domain_key(domain), *entropy])


def _uniform(rng: np.random.Generator, r) -> float:
    return float(rng.uniform(r[0], r[1]))


def _view_pose(rng: np.random.Generator, world: World, s: float) -> np.ndarray:
    """A random camera pose at arc length s: a lane, a little offset, yaw, height, pitch."""
    dom, road = world.domain, world.road
    lane = int(rng.integers(road.lanes)) if rng.random() < 0.3 else 0
    d = road.lane_width * (lane + 0.5) + rng.normal(0.0, 0.25)
    yaw = np.deg2rad(rng.normal(0.0, 1.5))
    return camera_pose(
        road.point(s, d),
        float(road.heading(s)) + yaw,
        _uniform(rng, dom.camera_height_m),
        np.deg2rad(_uniform(rng, dom.camera_pitch_deg)),
        np.deg2rad(rng.normal(0.0, 0.3)),
    )


def render_labeled_frame(
    domain: DomainPreset | str,
    seed,
    camera: Camera | None = None,
    labels: LabelConfig | None = None,
) -> Frame:
    """One random street seen from one random camera pose: the full :class:`Frame`.

    Args:
        domain: preset or its name.
        seed: an int or a list of ints (see :func:`frame_seed`).
        camera: defaults to :func:`kitti_camera`.
        labels: label rules.
    """
    dom = get_domain(domain)
    camera = camera or kitti_camera()
    rng = _rng(dom, seed)
    world = generate_world(rng, dom, -30.0, 180.0, clear_at=(0.0,))
    return render_view(world, 0.0, _view_pose(rng, world, 0.0), camera, rng, labels)


VIEWS_PER_STREET = 4  # dataset frames rendered from one street (world generation amortised)
VIEW_SPACING_M = 45.0  # distance between those views along the street


_STREET_CACHE: dict[tuple, World] = {}


def _street(dom: DomainPreset, seed: int, street: int) -> World:
    key = (dom, int(seed), int(street))
    if key not in _STREET_CACHE:
        _STREET_CACHE.clear()
        rng = _rng(dom, [int(seed), 3, int(street)])
        views = tuple(k * VIEW_SPACING_M for k in range(VIEWS_PER_STREET))
        _STREET_CACHE[key] = generate_world(rng, dom, -30.0, views[-1] + 180.0, clear_at=views)
    return _STREET_CACHE[key]


def render_dataset_frame(
    domain: DomainPreset | str,
    seed: int,
    index: int,
    camera: Camera | None = None,
    labels: LabelConfig | None = None,
) -> Frame:
    """Frame ``index`` of the labeled dataset with ``seed`` (what :func:`write_dataset` writes).

    Frames ``4k … 4k + 3`` are views of street ``k``, 45 m apart along it (each with its own
    lane, height, pitch, noise); the frame depends on (domain, seed, index) only.
    """
    dom = get_domain(domain)
    camera = camera or kitti_camera()
    street, view = divmod(int(index), VIEWS_PER_STREET)
    world = _street(dom, seed, street)
    rng = _rng(dom, frame_seed(seed, index, 4))
    pose = _view_pose(rng, world, view * VIEW_SPACING_M)
    return render_view(world, 0.0, pose, camera, rng, labels)


def render_frame(
    domain: DomainPreset | str, seed, camera: Camera | None = None
) -> tuple[np.ndarray, list[Detection]]:
    """``(image_bgr (H, W, 3) uint8, labels)`` of one random labeled frame."""
    frame = render_labeled_frame(domain, seed, camera)
    return frame.image, frame.labels


@dataclass
class Drive:
    """A camera driving through a world.

    Attributes:
        world: the street (static and moving cars, clutter).
        T_world_cam: (M, 4, 4) camera poses in the world's ground frame.
        times: (M,) seconds.
        seed: entropy of the drive (frame noise is drawn from it).
    """

    world: World
    T_world_cam: np.ndarray
    times: np.ndarray
    seed: list[int]


def simulate_drive(domain: DomainPreset | str, seed, frames: int, fps: float = 10.0) -> Drive:
    """A street and a smooth trajectory of ``frames`` poses through it.

    The camera follows the right lane's centre at a speed that varies smoothly (6–14 m/s),
    weaving a little inside the lane; its height and pitch oscillate like a car's suspension
    around the sequence's mounting values.
    """
    if frames < 1:
        raise ValueError(f"frames: expected ≥ 1, got {frames}")
    dom = get_domain(domain)
    entropy = list(seed) if isinstance(seed, (list, tuple)) else [int(seed)]
    rng = _rng(dom, entropy)
    times = np.arange(frames) / fps
    duration = float(times[-1]) if frames > 1 else 0.0
    v_mean = rng.uniform(7.0, 12.0)
    period = rng.uniform(8.0, 20.0)
    # Speed v + amp·sin: the gap to the car ahead (at speed v) varies by ±amp·period/2π ≤ 4 m.
    amp = min(rng.uniform(0.0, 0.25) * v_mean, 4.0 * 2 * np.pi / period)
    phase = rng.uniform(0, 2 * np.pi)
    # s(t) = v t + (amp period / 2π) (cos φ − cos(2π t / period + φ)): speed v + amp sin(...).
    s_cam = v_mean * times + amp * period / (2 * np.pi) * (
        np.cos(phase) - np.cos(2 * np.pi * times / period + phase)
    )
    length = float(s_cam[-1])
    world = generate_world(
        rng,
        dom,
        -30.0,
        length + 180.0,
        moving_duration=duration,
        clear_at=(0.0,),
        ego_speed=v_mean,
    )
    road = world.road
    height0 = _uniform(rng, dom.camera_height_m)
    pitch0 = np.deg2rad(_uniform(rng, dom.camera_pitch_deg))
    f_s = rng.uniform(0.8, 1.6)  # suspension frequency, Hz
    ph = rng.uniform(0, 2 * np.pi, 3)
    weave = 0.2 * np.sin(2 * np.pi * times / rng.uniform(6.0, 12.0) + ph[2])
    d = road.lane_width * 0.5 + weave
    # Heading: the road's, plus the weave's slope.
    dd_ds = np.gradient(d, s_cam) if frames > 2 else np.zeros(frames)
    psi = road.heading(s_cam) + np.arctan(dd_ds)
    heights = height0 + dom.suspension_height_m * np.sin(2 * np.pi * f_s * times + ph[0])
    pitches = pitch0 + np.deg2rad(dom.suspension_pitch_deg) * np.sin(
        2 * np.pi * f_s * times + ph[1]
    )
    xz = road.point(s_cam, d)
    poses = np.array(
        [camera_pose(xz[k], psi[k], heights[k], pitches[k]) for k in range(frames)]
    ).reshape(frames, 4, 4)
    return Drive(world=world, T_world_cam=poses, times=times, seed=entropy)


def render_drive_frame(
    drive: Drive, index: int, camera: Camera | None = None, labels: LabelConfig | None = None
) -> Frame:
    """Frame ``index`` of a drive."""
    camera = camera or kitti_camera()
    rng = np.random.default_rng([_domain_key(drive.world.domain), *drive.seed, 7, index])
    return render_view(
        drive.world, float(drive.times[index]), drive.T_world_cam[index], camera, rng, labels
    )
