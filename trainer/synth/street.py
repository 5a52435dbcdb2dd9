"""The street generator: road, markings, buildings, lots, clutter, parked and moving cars.

Objects never interpenetrate: every footprint is checked against the ones already placed
(separating-axis test in a spatial grid) before it is accepted.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from trainer.synth.cars import build_car_mesh, sample_car_shape
from trainer.synth.domains import DomainPreset
from trainer.synth.mesh import Mesh, quads_mesh
from trainer.synth.props import (
    build_building,
    build_ground_quads,
    build_hedge,
    build_pole,
    build_sign,
    build_tree,
)
from trainer.synth.road import Road, rotation_y_from_heading, sample_road
from trainer.synth.world import (
    SIDEWALK_HEIGHT,
    Lighting,
    Motion,
    Thing,
    World,
    footprints_overlap,
    rect_footprint,
)

__all__ = ["generate_world"]


def _seeded(build, seed: int, *args):
    """Calls ``build(np.random.default_rng(seed), *args)`` (a lazily built mesh)."""
    return build(np.random.default_rng(seed), *args)


def _uniform(rng: np.random.Generator, r) -> float:
    return float(rng.uniform(r[0], r[1]))


def _jitter(rng: np.random.Generator, colour, amount: float = 0.08) -> np.ndarray:
    return np.clip(np.asarray(colour, float) * rng.uniform(1 - amount, 1 + amount, 3), 0, 255)


def _sample_lighting(rng: np.random.Generator, dom: DomainPreset) -> Lighting:
    elevation = np.deg2rad(_uniform(rng, dom.sun_elevation_deg))
    azimuth = rng.uniform(-np.pi, np.pi)
    sun = np.array(
        [
            np.cos(elevation) * np.sin(azimuth),
            -np.sin(elevation),
            np.cos(elevation) * np.cos(azimuth),
        ]
    )
    return Lighting(
        sun=sun,
        sun_strength=_uniform(rng, dom.sun_strength),
        ambient=_uniform(rng, dom.ambient),
        exposure=_uniform(rng, dom.exposure),
        tint=np.asarray(dom.tint, float) / 255.0,
        sky_zenith=_jitter(rng, dom.sky_zenith, 0.05),
        sky_horizon=_jitter(rng, dom.sky_horizon, 0.05),
        haze_distance=_uniform(rng, dom.haze_distance_m),
        noise_sigma=_uniform(rng, dom.noise_sigma),
        blur_sigma=_uniform(rng, dom.blur_sigma_px),
        # Drawn only where a domain has grain, so other domains keep their random streams.
        grain_sigma=_uniform(rng, dom.grain_sigma) if max(dom.grain_sigma) > 0 else 0.0,
    )


class _Placer:
    """Keeps the footprints placed so far (in a 16 m grid) and rejects overlapping ones."""

    CELL = 16.0

    def __init__(self) -> None:
        self.grid: dict[tuple[int, int], list[tuple[np.ndarray, float, np.ndarray]]] = {}

    def try_place(self, poly: np.ndarray, margin: float = 0.25) -> bool:
        centre = poly.mean(axis=0)
        radius = float(np.max(np.linalg.norm(poly - centre, axis=1)))
        reach = radius + margin
        lo = np.floor((centre - reach) / self.CELL).astype(int)
        hi = np.floor((centre + reach) / self.CELL).astype(int)
        cells = [(i, j) for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1)]
        for cell in cells:
            for other_centre, other_radius, other in self.grid.get(cell, ()):
                gap = np.hypot(*(other_centre - centre)) - other_radius - reach
                if gap < 0 and footprints_overlap(poly, other, margin):
                    return False
        for cell in cells:  # stored in every cell it reaches into
            self.grid.setdefault(cell, []).append((centre, radius + margin, poly))
        return True


class _Builder:
    """Generation state: the road, the placer, the rng and the things placed so far."""

    def __init__(self, rng: np.random.Generator, dom: DomainPreset, road: Road) -> None:
        self.rng, self.dom, self.road = rng, dom, road
        self.placer = _Placer()
        self.things: list[Thing] = []
        self.next_track = 0
        self.ground_quads: dict[str, list[np.ndarray]] = {"lot": [], "patch": [], "mark": []}

    def add(self, thing: Thing, margin: float = 0.25) -> bool:
        poly = rect_footprint(thing.position, thing.yaw, thing.half_extent)
        if not self.placer.try_place(poly, margin):
            return False
        self.things.append(thing)
        return True

    def add_car(self, s: float, d: float, psi: float, motion: Motion | None = None) -> bool:
        dom = self.dom
        shape = sample_car_shape(
            self.rng, dom.car_palette, dom.car_palette_weights, dom.hatchback_share
        )
        xz = self.road.point(s, d)
        _, w, length = shape.dims
        thing = Thing(
            kind="car",
            make_mesh=partial(build_car_mesh, shape, dom.headlamp_colour, dom.tail_lamp_colour),
            position=np.array([xz[0], 0.0, xz[1]]),
            yaw=float(rotation_y_from_heading(psi)),
            half_extent=np.array([length / 2, w / 2]),
            track_id=self.next_track,
            shape=shape,
            motion=motion,
        )
        margin = 0.3 if motion is None else 0.0
        if motion is not None:  # moving cars: the lane is theirs; only check static things
            self.things.append(thing)
            self.next_track += 1
            return True
        if self.add(thing, margin):
            self.next_track += 1
            return True
        return False

    def add_prop(
        self, kind: str, make_mesh, s: float, d: float, psi: np.ndarray | float, half, height=0.0
    ):
        xz = self.road.point(s, d)
        thing = Thing(
            kind=kind,
            make_mesh=make_mesh,
            position=np.array([xz[0], -height, xz[1]]),
            yaw=float(rotation_y_from_heading(psi)),
            half_extent=np.asarray(half, float),
        )
        return self.add(thing, 0.1)


def _parking(b: _Builder, side: int, mode: int, s_lo: float, s_hi: float) -> None:
    """Parks cars along the kerb of ``side``: mode 0 parallel, 1 angled, 2 perpendicular."""
    road, rng = b.road, b.rng
    kerb = road.edge(side)
    strip = road.parking_right if side > 0 else road.parking_left
    s = s_lo + rng.uniform(0, 4)
    while s < s_hi:
        taken = rng.random() < b.dom.parked_density
        if mode == 0:
            step = rng.uniform(5.0, 6.5)
            d = kerb - side * (strip / 2 + rng.uniform(-0.15, 0.1))
            flip = rng.random() < 0.15
            psi = road.heading(s) + (0.0 if (side > 0) != flip else np.pi)
        else:
            angle = np.deg2rad(rng.uniform(40, 60) if mode == 1 else rng.uniform(82, 98))
            step = rng.uniform(2.6, 3.1) / np.sin(angle)
            d = kerb - side * (strip / 2 + rng.uniform(-0.1, 0.1))
            nose_in = rng.random() < 0.8
            psi = road.heading(s) + side * angle + (0.0 if nose_in else np.pi)
        if taken:
            b.add_car(s, float(d), float(psi))
        s += step


def _lot(b: _Builder, side: int, s0: float, s1: float, d_front: float) -> float:
    """A parking lot beside the street: a pad, a hedge in front, rows of cars. Returns depth."""
    rng, road, dom = b.rng, b.road, b.dom
    depth = rng.uniform(12.0, 20.0)
    ss = np.linspace(s0, s1, max(2, int((s1 - s0) / 4) + 1))
    near = road.point(ss, side * d_front)
    far = road.point(ss, side * (d_front + depth))
    for i in range(len(ss) - 1):
        b.ground_quads["lot"].append(np.array([near[i], near[i + 1], far[i + 1], far[i]]))
    # A hedge along the front with an entrance gap.
    gap = rng.uniform(s0 + 3, s1 - 7) if s1 - s0 > 12 else None
    hedge_h = rng.uniform(0.7, 1.3)
    pos = s0 + 0.5
    while pos < s1 - 1.0:
        seg = min(4.0, s1 - 0.5 - pos)
        if gap is None or not (gap - 2 < pos + seg / 2 < gap + 6):
            mid = pos + seg / 2
            colour = _jitter(rng, dom.foliage_colour, 0.1) * 0.8
            b.add_prop(
                "hedge",
                lambda seg=seg, c=colour, hh=hedge_h: build_hedge(seg - 0.05, 0.6, hh, c),
                mid,
                side * (d_front + 0.4),
                road.heading(mid),
                (seg / 2 - 0.03, 0.3),
            )
        pos += seg
    rows = [d_front + 3.4]
    if depth > 16:
        rows.append(d_front + depth - 3.0)
    for row in rows:
        s = s0 + rng.uniform(1.5, 3.0)
        while s < s1 - 1.5:
            if rng.random() < dom.parked_density:
                psi = road.heading(s) + side * np.pi / 2 + rng.normal(0, 0.12)
                psi += np.pi if rng.random() < 0.4 else 0.0
                b.add_car(s, side * (row + rng.uniform(-0.2, 0.2)), float(psi))
            s += rng.uniform(2.7, 3.2)
    return depth


def _street_side(b: _Builder, side: int, s_lo: float, s_hi: float) -> None:
    """Buildings, lots, trees and poles along one side of the street."""
    rng, road, dom = b.rng, b.road, b.dom
    kerb = abs(road.edge(side))
    walk = road.sidewalk(side)
    # Clutter on the sidewalk near the kerb first (it must win its place).
    length = s_hi - s_lo
    for kind, per100 in (("tree", dom.trees_per_100m), ("pole", dom.poles_per_100m)):
        for s in rng.uniform(s_lo, s_hi, rng.poisson(per100 * length / 100.0)):
            d = side * (kerb + rng.uniform(0.45, 0.8))
            psi = road.heading(s) - side * np.pi / 2
            seed = int(rng.integers(2**32))
            if kind == "tree":
                max_r = max(0.9, walk - 0.8 + dom.setback_m[0] - 0.2)
                make = partial(
                    _seeded, build_tree, seed, dom.trunk_colour, dom.foliage_colour, max_r
                )
                b.add_prop("tree", make, s, d, psi, (0.25, 0.25), SIDEWALK_HEIGHT)
            elif rng.random() < 0.6:
                make = partial(_seeded, build_pole, seed, dom.pole_colour, rng.uniform(5.5, 8.0))
                b.add_prop("pole", make, s, d, psi, (0.12, 0.12), SIDEWALK_HEIGHT)
            else:
                make = partial(_seeded, build_sign, seed, dom.pole_colour)
                b.add_prop("sign", make, s, d, psi + np.pi / 2, (0.1, 0.36), SIDEWALK_HEIGHT)
    # Plots: buildings or lots.
    s = s_lo
    while s < s_hi:
        plot = rng.uniform(8.0, 26.0)
        if rng.random() < dom.building_gap_prob:
            s += rng.uniform(3.0, 12.0)
            continue
        front = kerb + walk + _uniform(rng, dom.setback_m)
        mid = s + plot / 2
        if rng.random() < dom.lot_prob and plot > 10:
            _lot(b, side, s, s + plot, kerb + walk + 0.6)
        else:
            depth = rng.uniform(8.0, 16.0)
            height = _uniform(rng, dom.building_height_m)
            colour = _jitter(rng, dom.facade_palette[rng.integers(len(dom.facade_palette))])
            psi = road.heading(mid)
            facade_sign = -side  # object +z points left of the road
            xz = road.point(mid, side * (front + depth / 2))
            thing = Thing(
                kind="building",
                make_mesh=partial(
                    _seeded,
                    build_building,
                    int(rng.integers(2**32)),
                    plot - 0.2,
                    depth,
                    height,
                    colour,
                    dom.window_colour,
                    facade_sign,
                ),
                position=np.array([xz[0], -SIDEWALK_HEIGHT, xz[1]]),
                yaw=float(rotation_y_from_heading(psi)),
                half_extent=np.array([plot / 2 - 0.1, depth / 2]),
            )
            corners = rect_footprint(thing.position, thing.yaw, thing.half_extent)
            if np.all(np.abs(road.lateral_offset(corners)) > kerb + walk - 0.05):
                b.add(thing, 0.05)
        s += plot


def _stations(road: Road, s0: float, s1: float, fine: float = 4.0, coarse: float = 20.0):
    """Arc lengths splitting [s0, s1] into ground strips: ``fine`` on curves, ``coarse`` on
    straights (a strip is a flat quad, so curves need short ones)."""
    out = [s0]
    s = s0
    while s < s1:
        step = coarse
        probe = np.linspace(s, min(s + coarse, s1), 6)
        psi = road.heading(probe)
        if np.ptp(psi) > 0.01:  # more than ~0.6° of turn over the coarse step
            step = fine
        s = min(s + step, s1)
        out.append(s)
    return np.array(out)


def _markings(b: _Builder, s_lo: float, s_hi: float) -> None:
    """Lane markings and asphalt patches as flat quads on the road."""
    rng, road, dom = b.rng, b.road, b.dom

    def strip(s0, s1, d0, d1, key="mark"):
        ss = np.array([s0, s1]) if s1 - s0 <= 4.0 else _stations(road, s0, s1)
        a, c = road.point(ss, d0), road.point(ss, d1)
        for i in range(len(ss) - 1):
            b.ground_quads[key].append(np.array([a[i], a[i + 1], c[i + 1], c[i]]))

    solid = rng.random() < dom.centre_line_solid
    lines = [(0.0, solid)] + [(k * road.lane_width, False) for k in range(1, road.lanes)]
    lines += [(-k * road.lane_width, False) for k in range(1, road.lanes)]
    for d, is_solid in lines:
        if is_solid:
            strip(s_lo, s_hi, d - 0.07, d + 0.07)
        else:
            for s in np.arange(s_lo, s_hi, 9.0):
                strip(s, s + 3.0, d - 0.07, d + 0.07)
    for side in (1, -1):  # edge lines between the lanes and the parking strip
        if (road.parking_right if side > 0 else road.parking_left) > 0:
            d = side * road.lanes * road.lane_width
            strip(s_lo, s_hi, d - 0.06, d + 0.06)
    n = rng.poisson(dom.road_patches_per_100m * (s_hi - s_lo) / 100.0)
    for s in rng.uniform(s_lo, s_hi, n):
        d = rng.uniform(road.edge(-1), road.edge(1))
        length, width = rng.uniform(1.0, 6.0), rng.uniform(0.6, 2.5)
        strip(s, s + length, d - width / 2, d + width / 2, "patch")


def _ground(b: _Builder, s_lo: float, s_hi: float) -> list[Mesh]:
    """The flat layers: verge, road, patches, markings, lots, sidewalks (raised), kerbs."""
    rng, road, dom = b.rng, b.road, b.dom
    ss = _stations(road, s_lo, s_hi)

    def band(d0: float, d1: float) -> np.ndarray:
        a, c = road.point(ss, d0), road.point(ss, d1)
        return np.stack([a[:-1], a[1:], c[1:], c[:-1]], axis=1)  # (M, 4, 2)

    def layer(quads, colour, height=0.0, vary=0.04) -> Mesh:
        quads = np.asarray(quads, float).reshape(-1, 4, 2)
        colours = np.clip(
            np.asarray(colour, float) * rng.uniform(1 - vary, 1 + vary, (len(quads), 1)), 0, 255
        )
        return build_ground_quads(quads, colours, height)

    centre = road.point(0.5 * (s_lo + s_hi), 0.0)
    big = 3000.0
    verge = (centre + np.array([[-big, -big], [big, -big], [big, big], [-big, big]]))[None]
    layers = [layer(verge, dom.verge_colour, vary=0.0)]
    layers.append(layer(band(road.edge(-1), road.edge(1)), dom.road_colour, vary=0.03))
    layers.append(layer(b.ground_quads["patch"], dom.road_patch_colour, vary=0.06))
    layers.append(layer(b.ground_quads["mark"], dom.marking_colour, vary=0.03))
    layers.append(layer(b.ground_quads["lot"], dom.lot_colour, vary=0.03))
    for side in (1, -1):
        k = road.edge(side)
        w = road.sidewalk(side)
        layers.append(layer(band(k, k + side * w), dom.sidewalk_colour, SIDEWALK_HEIGHT, 0.05))
    # Kerb faces: vertical strips at the road edge, facing the road.
    kerb_meshes = []
    psi = road.heading(0.5 * (ss[1:] + ss[:-1]))
    for side in (1, -1):
        a = road.point(ss, road.edge(side))
        m = len(ss) - 1
        quads = np.zeros((m, 4, 3))
        quads[:, 0, [0, 2]], quads[:, 1, [0, 2]] = a[:-1], a[1:]
        quads[:, 2, [0, 2]], quads[:, 3, [0, 2]] = a[1:], a[:-1]
        quads[:, 2:, 1] = -SIDEWALK_HEIGHT
        normals = -side * np.stack([np.cos(psi), np.zeros(m), -np.sin(psi)], axis=1)
        colours = np.tile(np.asarray(dom.kerb_colour, float), (m, 1))
        kerb_meshes.append(quads_mesh(quads, normals, colours))
    return layers + kerb_meshes


def generate_world(
    rng: np.random.Generator,
    domain: DomainPreset,
    s_lo: float,
    s_hi: float,
    moving_duration: float = 0.0,
    clear_at: tuple[float, ...] = (),
    ego_speed: float | None = None,
) -> World:
    """Generates a street covering arc lengths [s_lo, s_hi].

    Args:
        rng: the generator (all randomness of the world comes from it).
        domain: the preset.
        s_lo, s_hi: extent of the street, metres.
        moving_duration: seconds the moving cars must stay on the road (sequences).
        clear_at: arc lengths of camera positions: at t = 0 no moving car in a right-hand
            lane starts within 8 m behind to 15 m ahead of them.
        ego_speed: if given (a drive), the cars of right lane 0 — the camera's lane — drive
            at this speed and start ahead of the first camera position, so they keep their gap.
    """
    dom = domain
    lanes = int(rng.choice(dom.lanes_per_direction))
    lane_w = _uniform(rng, dom.lane_width_m)
    modes = []
    widths = []
    for _ in range(2):
        mode = int(rng.choice(3, p=np.asarray(dom.parking_modes) / np.sum(dom.parking_modes)))
        none = rng.random() < 0.15
        modes.append(-1 if none else mode)
        widths.append(0.0 if none else (2.2, 5.4, 5.6)[mode])  # fits any car at any angle
    road = sample_road(
        rng,
        s_lo - 40.0,
        s_hi + 40.0,
        lanes,
        lane_w,
        widths[0],
        widths[1],
        rng.uniform(2.0, 4.0),
        rng.uniform(2.0, 4.0),
    )
    b = _Builder(rng, dom, road)
    lighting = _sample_lighting(rng, dom)
    for side, mode in zip((1, -1), modes, strict=True):
        if mode >= 0:
            _parking(b, side, mode, s_lo, s_hi)
    for side in (1, -1):
        _street_side(b, side, s_lo, s_hi)
    _markings(b, s_lo, s_hi)
    # Moving cars: per lane a speed; cars spaced along the lane.
    for side in (1, -1):
        for lane in range(lanes):
            d = side * lane_w * (lane + 0.5)
            speed = side * rng.uniform(6.0, 14.0)
            ego_lane = side > 0 and lane == 0 and ego_speed is not None
            if ego_lane and ego_speed is not None:  # the second test for the type checker
                speed = ego_speed
            span_lo = s_lo - (abs(speed) * moving_duration if side > 0 else 0.0)
            span_hi = s_hi + (abs(speed) * moving_duration if side < 0 else 0.0)
            n = rng.poisson(dom.moving_cars_per_100m * (span_hi - span_lo) / 100.0)
            starts = np.sort(rng.uniform(span_lo, span_hi, n))
            last = -np.inf
            for s0 in starts:
                if s0 - last < 12.0:
                    continue
                if side > 0 and any(-8.0 < s0 - c < 15.0 for c in clear_at):
                    continue
                if ego_lane and clear_at and s0 < min(clear_at):
                    continue
                last = s0
                psi = road.heading(s0) + (0.0 if side > 0 else np.pi)
                dd = d + rng.uniform(-0.25, 0.25)
                b.add_car(float(s0), dd, float(psi), Motion(float(s0), dd, speed))
    ground = _ground(b, s_lo - 30.0, s_hi + 30.0)
    return World(domain=dom, road=road, lighting=lighting, ground=ground, things=b.things)
