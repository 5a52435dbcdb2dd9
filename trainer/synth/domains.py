"""Domain presets of the synthetic world: how one "city" differs from another.

A preset fixes the distributions the world generator draws from: facades, road surface, lighting,
car palettes and their frequencies, parking layouts, clutter density and the camera mounting.
The geometry of cars (sizes, shapes) is the same in every domain, so the task stays the same;
the presets differ mostly in appearance, which is what a domain gap between two cities or two
seasons looks like. Colours are BGR (OpenCV order), 0..255.

Tuning the gap: ``source`` vs ``target`` differ in every appearance field below. The quickest
knob is a blend: ``get_domain("target@0.6")`` is the preset 60 % of the way from ``source`` to
``target`` (:func:`interpolate_domains`; every number, range and colour interpolated), so the
gap narrows continuously as the fraction goes to 0. For finer control, move single fields of
``TARGET`` towards ``SOURCE`` (palettes and lighting matter most) or further away.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, fields, replace

__all__ = ["DOMAINS", "DomainPreset", "get_domain", "interpolate_domains"]

Colour = tuple[int, int, int]
Range = tuple[float, float]


@dataclass(frozen=True)
class DomainPreset:
    """Distributions of one domain. Ranges are (low, high), drawn uniformly unless noted."""

    name: str  # preset name, written to manifests
    # --- Sky, light, camera exposure --------------------------------------------------------
    sky_zenith: Colour = (200, 140, 90)  # sky colour at the top of the image
    sky_horizon: Colour = (235, 215, 200)  # sky colour at the horizon
    sun_elevation_deg: Range = (25.0, 60.0)  # sun height above the horizon
    sun_strength: Range = (0.45, 0.65)  # diffuse (direct sun) share of the light
    ambient: Range = (0.45, 0.6)  # ambient (sky) share of the light
    exposure: Range = (0.9, 1.15)  # global brightness multiplier
    tint: Colour = (255, 255, 255)  # colour of the light (white balance), 255 = neutral
    haze_distance_m: Range = (250.0, 450.0)  # distance at which haze reaches 63 %
    noise_sigma: Range = (2.0, 4.0)  # sensor noise, grey levels (std of a uniform draw)
    blur_sigma_px: Range = (0.5, 0.8)  # Gaussian blur at 1242 px width (scaled with the image)
    grain_sigma: Range = (0.0, 0.0)  # coarse sensor noise, grey levels (Gaussian std) in 2 px
    # cells at 1242 px width (scaled with the image like the blur, so it survives downscaling)
    # --- Ground -----------------------------------------------------------------------------
    road_colour: Colour = (88, 90, 92)  # asphalt
    road_patch_colour: Colour = (70, 72, 74)  # repaired asphalt patches
    road_patches_per_100m: float = 4.0  # mean number of patches
    marking_colour: Colour = (225, 228, 230)  # lane markings
    centre_line_solid: float = 0.2  # probability that the centre line is solid, not dashed
    kerb_colour: Colour = (160, 165, 168)  # kerb stones
    sidewalk_colour: Colour = (150, 158, 165)  # pavement
    verge_colour: Colour = (70, 120, 95)  # ground beyond the sidewalks (grass, dirt)
    lot_colour: Colour = (95, 98, 100)  # parking lot asphalt
    # --- Buildings --------------------------------------------------------------------------
    facade_palette: tuple[Colour, ...] = (
        (150, 190, 215),
        (120, 150, 200),
        (180, 200, 210),
        (90, 110, 170),
        (200, 210, 220),
    )  # facade colours (plaster, brick, sandstone)
    window_colour: Colour = (90, 70, 60)  # window glass
    building_height_m: Range = (7.0, 20.0)  # building heights
    building_gap_prob: float = 0.25  # probability of a gap between two buildings
    setback_m: Range = (0.0, 2.0)  # building front behind the sidewalk
    # --- Clutter ----------------------------------------------------------------------------
    trees_per_100m: float = 6.0  # street trees per side and 100 m
    poles_per_100m: float = 5.0  # lamp posts, sign posts per side and 100 m
    foliage_colour: Colour = (60, 130, 70)  # tree canopies
    trunk_colour: Colour = (50, 65, 80)  # tree trunks
    pole_colour: Colour = (90, 95, 100)  # lamp posts
    # --- Cars -------------------------------------------------------------------------------
    car_palette: tuple[Colour, ...] = (
        (235, 235, 235),
        (190, 190, 195),
        (40, 40, 45),
        (150, 60, 30),
        (40, 40, 170),
        (110, 110, 115),
    )  # body colours (white, silver, black, blue, red, grey)
    car_palette_weights: tuple[float, ...] = (0.25, 0.25, 0.2, 0.1, 0.1, 0.1)  # frequencies
    parked_density: float = 0.4  # probability that a parking slot is taken
    parking_modes: tuple[float, float, float] = (0.7, 0.15, 0.15)  # parallel, angled, perpendicular
    lot_prob: float = 0.15  # probability that a building plot is a parking lot instead
    moving_cars_per_100m: float = 2.0  # moving cars per lane and 100 m
    hatchback_share: float = 0.4  # share of hatchbacks/estates (cabin to the rear) vs saloons
    headlamp_colour: Colour = (215, 235, 245)  # front lamps (self-lit)
    tail_lamp_colour: Colour = (30, 30, 200)  # rear lamps (self-lit): red
    # --- Camera -----------------------------------------------------------------------------
    camera_height_m: Range = (1.6, 1.75)  # mounting height per sequence/frame
    camera_pitch_deg: Range = (-0.75, 0.75)  # pitch (positive = looking down), per sequence
    suspension_pitch_deg: float = 0.35  # amplitude of pitch oscillation over a drive
    suspension_height_m: float = 0.02  # amplitude of height oscillation over a drive
    lanes_per_direction: tuple[int, ...] = (1, 1, 2)  # drawn uniformly from these
    lane_width_m: Range = (3.0, 3.6)  # lane widths
    extra: dict = field(default_factory=dict, compare=False)  # free-form notes for manifests

    def as_dict(self) -> dict:
        """JSON-ready dict of every field (tuples become lists)."""
        return asdict(self)

    def with_(self, **changes) -> DomainPreset:
        """A copy with some fields replaced (for tuning the gap)."""
        return replace(self, **changes)


SOURCE = DomainPreset(name="source")

# A northern city in autumn under an overcast sky, seen by a worse camera: flat, cooler light,
# concrete and dark brick, lighter worn asphalt, darker and more saturated cars with amber
# (not red) tail lamps, more trees and poles, denser haze, more blur and a coarse sensor grain.
# The gap is made of appearance that varies from frame to frame (grain and noise make single-
# frame depth and heading jitter; the weaker front/back cue makes the source model flip some
# frames of a car, not all), which a map of several frames can average out. The camera is
# mounted as in ``source``: a calibration offset would bias every frame alike, which no fusion
# of frames can correct.
TARGET = DomainPreset(
    name="target",
    sky_zenith=(170, 160, 150),
    sky_horizon=(205, 205, 200),
    sun_elevation_deg=(8.0, 25.0),
    sun_strength=(0.15, 0.3),
    ambient=(0.65, 0.8),
    exposure=(0.75, 0.95),
    tint=(255, 240, 225),
    haze_distance_m=(70.0, 120.0),
    noise_sigma=(4.0, 7.0),
    blur_sigma_px=(1.0, 1.4),
    grain_sigma=(14.0, 20.0),
    road_colour=(118, 118, 116),
    road_patch_colour=(80, 82, 84),
    road_patches_per_100m=10.0,
    marking_colour=(150, 215, 225),
    centre_line_solid=0.6,
    kerb_colour=(120, 122, 125),
    sidewalk_colour=(105, 110, 112),
    verge_colour=(50, 95, 120),
    lot_colour=(110, 112, 112),
    facade_palette=((130, 130, 130), (60, 60, 110), (160, 165, 160), (90, 100, 105)),
    window_colour=(120, 110, 100),
    building_height_m=(10.0, 28.0),
    building_gap_prob=0.15,
    trees_per_100m=14.0,
    poles_per_100m=10.0,
    foliage_colour=(40, 110, 170),
    trunk_colour=(40, 45, 55),
    car_palette=(
        (30, 30, 30),
        (70, 50, 30),
        (30, 90, 30),
        (40, 120, 200),
        (160, 160, 150),
        (30, 30, 120),
    ),
    car_palette_weights=(0.3, 0.15, 0.1, 0.1, 0.2, 0.15),
    parked_density=0.45,
    parking_modes=(0.6, 0.2, 0.2),
    lot_prob=0.2,
    moving_cars_per_100m=2.5,
    hatchback_share=0.6,
    tail_lamp_colour=(90, 150, 225),
)

# Held out for testing generalisation: a warm dusk in a southern town, low orange sun, long
# haze, pastel facades, pale concrete road, bright small cars, little parking.
HELDOUT = DomainPreset(
    name="heldout",
    sky_zenith=(140, 100, 110),
    sky_horizon=(150, 190, 240),
    sun_elevation_deg=(4.0, 15.0),
    sun_strength=(0.5, 0.7),
    ambient=(0.3, 0.45),
    exposure=(0.8, 1.0),
    tint=(200, 225, 255),
    haze_distance_m=(150.0, 300.0),
    noise_sigma=(4.0, 7.0),
    road_colour=(140, 145, 150),
    road_patch_colour=(110, 115, 120),
    marking_colour=(60, 200, 235),
    kerb_colour=(200, 200, 205),
    sidewalk_colour=(170, 190, 205),
    verge_colour=(80, 140, 150),
    lot_colour=(130, 135, 140),
    facade_palette=((170, 210, 240), (200, 200, 250), (150, 220, 220), (230, 230, 240)),
    window_colour=(60, 50, 45),
    building_height_m=(5.0, 12.0),
    trees_per_100m=3.0,
    foliage_colour=(50, 150, 110),
    car_palette=((60, 200, 240), (40, 40, 220), (220, 220, 220), (200, 140, 60), (60, 160, 60)),
    car_palette_weights=(0.2, 0.2, 0.3, 0.15, 0.15),
    parked_density=0.35,
    parking_modes=(0.5, 0.4, 0.1),
    moving_cars_per_100m=1.5,
    hatchback_share=0.7,
    camera_pitch_deg=(-1.25, 0.25),
)

DOMAINS: dict[str, DomainPreset] = {d.name: d for d in (SOURCE, TARGET, HELDOUT)}


_CHOICES = ("lanes_per_direction",)  # fields that are sets of discrete choices


def _lerp(a, b, t: float):
    """Interpolates numbers, and tuples element-wise (cycling the shorter one)."""
    if isinstance(a, tuple):
        n = max(len(a), len(b))
        return tuple(_lerp(a[i % len(a)], b[i % len(b)], t) for i in range(n))
    value = (1.0 - t) * a + t * b
    return round(value) if isinstance(a, int) and isinstance(b, int) else float(value)


def interpolate_domains(a: DomainPreset, b: DomainPreset, t: float) -> DomainPreset:
    """The preset a fraction ``t`` ∈ [0, 1] of the way from ``a`` to ``b``.

    Numbers and ranges interpolate linearly; colours interpolate channel-wise; palettes pair
    their entries in order (the shorter one cycled) and interpolate them and their weights;
    sets of discrete choices (lanes per direction) come from the nearer preset.
    """
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"blend fraction: expected 0 ≤ t ≤ 1, got {t}")
    if t in (0.0, 1.0):
        return a if t == 0.0 else b
    changes = {}
    for f in fields(DomainPreset):
        if f.name in ("name", "extra"):
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        changes[f.name] = (va if t < 0.5 else vb) if f.name in _CHOICES else _lerp(va, vb, t)
    return replace(a, name=f"{b.name}@{t:g}", extra={"blend": [a.name, b.name, t]}, **changes)


_BLEND = re.compile(r"^(?P<name>[a-z_]+)@(?P<t>[0-9]*\.?[0-9]+)$")


def get_domain(domain: DomainPreset | str) -> DomainPreset:
    """The preset named ``domain`` (or ``domain`` itself).

    ``"NAME@T"`` is the blend a fraction T of the way from ``source`` to preset NAME
    (``"target@0.5"``). Unknown names and fractions outside [0, 1] raise ValueError.
    """
    if isinstance(domain, DomainPreset):
        return domain
    match = _BLEND.match(domain)
    if match and match["name"] in DOMAINS:
        return interpolate_domains(SOURCE, DOMAINS[match["name"]], float(match["t"]))
    if domain not in DOMAINS:
        raise ValueError(
            f"unknown domain {domain!r}; expected one of {sorted(DOMAINS)} or NAME@T (0 ≤ T ≤ 1)"
        )
    return DOMAINS[domain]
