"""Settings of the landmark map: :class:`MapConfig`, six groups of typed, bounded, documented
options.

The groups follow the map's concepts: :class:`AssociationOptions` (what the map takes in and
how a detection finds its landmark), :class:`FusionOptions` (how a landmark's observations
are weighed and fused), :class:`MotionOptions` (parked or moving, and how a moving car is
followed), :class:`ExistenceOptions` (labels by evidence), :class:`LabelOptions` (which
landmark is labelled in which frame) and :class:`CalibrationOptions` (what the map calibrates
from the drive itself: the detector's depth scale, the road's heading). JSON form:
``{"association": {...}, "fusion": {...}, ...}`` (:meth:`MapConfig.as_dict`); each group's
omitted fields keep their defaults.

Earlier versions had one flat list of 66 fields. :meth:`MapConfig.from_dict` still reads that
form (stored map states, stored session options, ``--config`` files), through
:data:`FLAT_NAMES`: every old name, most of them now a field of the same name in its group,
some renamed where the group says it (``motion_z`` is ``motion.z``, ``existence_labels`` is
``existence.enabled``).

Every field is declared with :func:`option`, which records its bounds (or its choices) and
one line of help next to its default. Each group's ``__post_init__`` checks every field
against them — type first (``"1"`` is no number, ``True`` no count, ``"Car"`` no list of
classes), then the bounds — so a map can never be built from a setting that would make it
fail or run without end later (a 0.1 mm hash cell, a negative ORB feature count, an
infinite cost gate). The same table drives the service's typed session options
(``service.schemas``), so the HTTP contract and the map cannot disagree.

The bounds are generous — they admit every setting that makes sense for a car map — and
exist to keep each frame's cost bounded, not to tune anything.
"""

from __future__ import annotations

import functools
import math
import types
import typing
from dataclasses import dataclass, field, fields, replace
from typing import Any

__all__ = [
    "FLAT_NAMES",
    "GROUPS",
    "AssociationOptions",
    "CalibrationOptions",
    "ExistenceOptions",
    "FusionOptions",
    "LabelOptions",
    "MapConfig",
    "MotionOptions",
    "OptionSpec",
    "grouped",
    "option",
    "option_specs",
]


@dataclass(frozen=True)
class OptionSpec:
    """What a :class:`MapConfig` field accepts.

    Attributes:
        help: one line: what the field does.
        ge, le: inclusive bounds of a number (None: unbounded on that side).
        gt: exclusive lower bound of a number (None: none).
        choices: the accepted strings of a string field.
        max_items: the most entries of a list field.
    """

    help: str
    ge: float | None = None
    le: float | None = None
    gt: float | None = None
    choices: tuple[str, ...] | None = None
    max_items: int | None = None


def option(
    default: Any,
    help: str,
    *,
    ge: float | None = None,
    le: float | None = None,
    gt: float | None = None,
    choices: tuple[str, ...] | None = None,
    max_items: int | None = None,
) -> Any:
    """A dataclass field with its :class:`OptionSpec` in the field's metadata."""
    spec = OptionSpec(help, ge, le, gt, choices, max_items)
    if isinstance(default, tuple):
        return field(default_factory=lambda: default, metadata={"spec": spec})
    return field(default=default, metadata={"spec": spec})


class _Group:
    """Checks and JSON form shared by the option groups (each a dataclass of :func:`option`
    fields)."""

    def __post_init__(self) -> None:
        # A class is hashable; mypy checks type[_Group] against Hashable by its instances' hash.
        for name, kind, spec in _table(type(self)):  # type: ignore[arg-type]
            object.__setattr__(self, name, _checked(name, getattr(self, name), kind, spec))

    def as_dict(self) -> dict:
        # Field by field (every value is a scalar, None or a tuple of names), not
        # dataclasses.asdict, whose recursion costs 10× more: each map delta carries it.
        out = {name: getattr(self, name) for name in self._names()}
        if "classes" in out:
            out["classes"] = list(out["classes"])
        return out

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(name for name, _, _ in _table(cls))  # type: ignore[arg-type]  # as above


@functools.cache
def _table(group: type) -> tuple[tuple[str, Any, OptionSpec], ...]:
    """(name, type, spec) of each field of an option group (type hints resolve slowly: once)."""
    hints = typing.get_type_hints(group)
    return tuple((f.name, hints[f.name], f.metadata["spec"]) for f in fields(group))


@dataclass(frozen=True)
class AssociationOptions(_Group):
    """What the map takes in and how a detection finds its landmark
    (:mod:`mapping.map.association`): the 3D gates, the cost of a pair and the merge of
    fragments."""

    score_threshold: float = option(
        0.3, "detections scoring below are ignored by the map (as given: the score "
        "self-calibration, calibration.score_scale_landmarks, scales only the label policy's "
        "thresholds)", ge=0.0, le=1.0,
    )  # fmt: skip
    classes: tuple[str, ...] = option(
        ("Car",), "detection types the map takes in (a list of names)", max_items=64
    )
    max_range: float = option(
        100.0, "metres: landmarks further from the camera take no part", gt=0.0, le=1000.0
    )
    hash_cell: float = option(
        25.0,
        "unused since the map's neighbour index became a k-d tree (it needs no cell "
        "size); still read, so that stored settings and clients that set it keep working",
        ge=1.0,
        le=1000.0,
    )
    gate_along_abs: float = option(
        2.0, "metres: 3D gate along the viewing ray at depth 0", gt=0.0, le=100.0
    )
    gate_along_rel: float = option(0.25, "growth of that gate per metre of depth", ge=0.0, le=10.0)
    gate_perp_abs: float = option(
        0.8, "metres: 3D gate across the ray at depth 0", gt=0.0, le=100.0
    )
    gate_perp_rel: float = option(0.02, "growth of that gate per metre of depth", ge=0.0, le=10.0)
    iou_weight: float = option(1.0, "association cost weight of (1 − IoU)", ge=0.0, le=100.0)
    distance_weight: float = option(
        1.0, "association cost weight of the normalised 3D distance", ge=0.0, le=100.0
    )
    descriptor_weight: float = option(
        0.5, "association cost weight of (1 − ORB similarity)", ge=0.0, le=100.0
    )
    iou_min: float = option(
        0.1, "pairs whose landmark is visible need at least this IoU", ge=0.0, le=1.0
    )
    iou_rescue: float = option(
        0.5, "IoU that admits a pair out to twice the 3D gate", ge=0.0, le=1.0
    )
    descriptor_rescue: float = option(
        0.3, "ORB similarity that admits a pair out to twice the gate", ge=0.0, le=1.0
    )
    max_cost: float = option(
        1.3,
        "assigned pairs costing more start a new landmark instead (< 0: no association)",
        ge=-1.0,
        le=1000.0,
    )
    merge_distance_abs: float = option(
        1.0,
        "metres: never co-observed landmarks this close are merged (< 0: never)",
        ge=-1.0,
        le=100.0,
    )
    merge_distance_rel: float = option(
        0.05, "merge distance growth per metre of observation depth", ge=0.0, le=10.0
    )
    orb_features: int = option(32, "ORB keypoints per detection crop", ge=1, le=1000)
    max_descriptors: int = option(
        64, "ORB descriptors a landmark keeps (most recent)", ge=1, le=10000
    )


@dataclass(frozen=True)
class FusionOptions(_Group):
    """How a landmark's observations are weighed and fused (:mod:`mapping.map.fusion`): the
    noise model, the outlier tests, and which headings the fusion vouches for."""

    weighting: str = option(
        "score", "fusion weights: 'score' or 'sigma' (sigma falls back to score)",
        choices=("score", "sigma"),
    )  # fmt: skip
    depth_sigma_abs: float = option(
        0.3, "metres: assumed depth noise at depth 0 (score weighting)", gt=0.0, le=100.0
    )
    depth_sigma_rel: float = option(0.08, "assumed depth noise per metre of depth", ge=0.0, le=10.0)
    perp_sigma_abs: float = option(
        0.2, "metres: assumed cross-ray position noise at depth 0", gt=0.0, le=100.0
    )
    perp_sigma_rel: float = option(
        0.01, "assumed cross-ray noise per metre of depth", ge=0.0, le=10.0
    )
    sigma_floor: float = option(
        0.05, "metres / radians: smallest σ taken from a detection", gt=0.0, le=10.0
    )
    outlier_threshold: float = option(
        3.0, "normalised residual beyond which an observation is rejected", gt=0.0, le=1000.0
    )
    axis_tolerance_deg: float = option(
        45.0, "heading further off the consensus axis is an outlier", ge=0.0, le=180.0
    )
    appearance_heading_views: int = option(
        0, "inlier views that vouch for a heading read from appearance alone (0: none do; "
        "only the direction of travel vouches for a heading)", ge=0, le=1000,
    )  # fmt: skip


@dataclass(frozen=True)
class MotionOptions(_Group):
    """Whether a landmark is parked or moving (the motion test), and how a moving one is
    followed and labelled."""

    min_observations: int = option(4, "observations before the motion test runs", ge=1, le=1000)
    min_displacement: float = option(
        1.5, "metres of apparent travel a moving object needs", ge=0.0, le=1000.0
    )
    scale_tolerance: float = option(
        0.15, "depth scale error the static model may explain", ge=0.0, le=1.0
    )
    z: float = option(3.0, "significance (σ) of the apparent motion", gt=0.0, le=100.0)
    static_drift_abs: float = option(
        0.5, "metres: the motion still compatible with the observations", ge=0.0, le=100.0
    )
    static_drift_rel: float = option(
        0.03, "(|v| + 2σ_v) × gap may not exceed abs + rel × depth", ge=0.0, le=1.0
    )
    policy: str = option(
        "track", "'track': label moving objects where observed; 'drop': never",
        choices=("track", "drop"),
    )  # fmt: skip
    window: int = option(
        5, "observed frames either side used for a moving object's local fit", ge=1, le=1000
    )
    max_gap: int = option(
        1, "moving objects are labelled only this close to an observation", ge=0, le=1000
    )
    fit_bridging: bool = option(
        True, "... or farther, inside their observed span, while the local fit's position "
        "uncertainty (|σ_v| × frames to the nearest observation) stays within "
        "static_drift_abs + static_drift_rel × depth",
    )  # fmt: skip
    fit_extrapolation: bool = option(
        True, "... and past the first or last observation, no further than "
        "labels.extrapolate_frames, while that bound holds",
    )  # fmt: skip
    heading: bool = option(True, "a moving object's heading is its direction of travel")
    heading_sigma_deg: float = option(
        10.0, "... where the track gives it this precisely", gt=0.0, le=180.0
    )
    heading_min_ratio: float = option(
        0.3, "... for objects this much faster than the camera", ge=0.0, le=100.0
    )


@dataclass(frozen=True)
class ExistenceOptions(_Group):
    """Labels by evidence (:mod:`mapping.labels.existence`): a landmark labels where its
    existence probability, accumulated over its hits and its explained misses, reaches
    ``threshold``."""

    enabled: bool = option(
        False, "label by evidence (mapping.labels.existence): landmarks whose existence probability "
        "reaches threshold label, and misses are bridged where the map explains them "
        "(false: by labels.confirm_score and labels.bridge_frames)",
    )  # fmt: skip
    threshold: float = option(0.95, "the probability a landmark needs to label", ge=0.0, le=1.0)
    window: int = option(
        15, "frames before the first / after the last observation where a static "
        "landmark is expected", ge=0, le=1000,
    )  # fmt: skip
    prior_strength: float = option(
        5.0, "pseudo-counts that shrink a visibility bin's calibration to the pooled",
        gt=0.0, le=10000.0,
    )  # fmt: skip
    bridge_miss_probability: float = option(
        0.05, "a run of misses is bridged while its per-frame probability under a "
        "real object (geometric mean) is at least this", ge=0.0, le=1.0,
    )  # fmt: skip


@dataclass(frozen=True)
class LabelOptions(_Group):
    """Which landmark is labelled in which frame (:mod:`mapping.labels.labeling`): confirmation,
    bridging of unobserved frames, and the visibility a label needs."""

    frame_window: int = option(
        15, "static: labelled between agreeing observations this close each side", ge=1, le=10**5
    )
    bridge_frames: int = option(
        10, "... that leave at most this many unobserved frames between them", ge=1, le=10**5
    )
    hole_probability: float = option(
        0.01, "... and whose misses in a row are at least this probable", ge=0.0, le=1.0
    )
    extrapolate_frames: int = option(
        3, "... or this close to one, with none on the other side", ge=0, le=10**5
    )
    min_observations: int = option(
        5, "inlier observations a landmark needs before it emits labels", ge=1, le=1000
    )
    confirm_score: float = option(
        0.7, "... and one of them scoring at least this (confirmation), in the run of "
        "observations around the frame (successive ones within frame_window)", ge=0.0, le=1.0,
    )  # fmt: skip
    parallax_confirmation: bool = option(
        False, "... or, for a parked car, min_observations of the run's views that follow a "
        "point fixed in the world, not one fixed in the image (mapping.labels.confirmation; it "
        "also confirms static non-cars that the detector keeps reading as cars)",
    )  # fmt: skip
    road_confirm_score: float | None = option(
        0.45, "... or, for a parked car that lines up with the road (the drive's own "
        "calibration, mapping.labels.road_heading: posterior ≥ calibration.road_heading_posterior), "
        "one scoring at least this (mapping.labels.confirmation; null: off)", ge=0.0, le=1.0,
    )  # fmt: skip
    road_confirm_alpha: float = option(
        0.05, "... on a drive whose parked landmarks scoring below confirm_score line up with "
        "the road more often than random headings would, at this significance", ge=0.0, le=1.0,
    )  # fmt: skip
    road_confirm_purity: float = option(
        0.9, "... and whose estimated share of cars among those that line up is at least this",
        ge=0.0, le=1.0,
    )  # fmt: skip
    passthrough_score: float = option(
        0.8, "before that, detections this confident label their frame (> 1: none do)",
        ge=0.0, le=2.0,
    )  # fmt: skip
    passthrough_backed_score: float | None = option(
        None, "... or this confident, with ≥ 2 inliers (null: off)", ge=0.0, le=1.0
    )
    min_depth: float = option(
        1.0, "metres: labels need the box centre this far in front of camera 2", ge=0.0, le=100.0
    )
    max_truncated: float = option(
        1.0, "labels truncated more than this are not emitted (1: every car in view; each "
        "label's truncated field says how much, for the consumer to choose)", ge=0.0, le=1.0,
    )  # fmt: skip
    hide_coverage: float = option(
        1.0, "a landmark covered this much by nearer ones is not labelled (1: only one "
        "covered wholly; each label's occluded field says how much)", ge=0.0, le=1.0,
    )  # fmt: skip
    observed_iou: float = option(
        0.5, "in an observed frame, a label needs this IoU with what was seen", ge=0.0, le=1.0
    )
    nms_iou: float = option(
        0.7, "labels overlapping more keep only the most confident", ge=0.0, le=1.0
    )


@dataclass(frozen=True)
class CalibrationOptions(_Group):
    """What the map calibrates from the drive itself: the detector's depth scale
    (:mod:`mapping.labels.depth_scale`), its score scale (:mod:`mapping.labels.score_scale`) and the road's
    heading (:mod:`mapping.labels.road_heading`)."""

    depth_scale_landmarks: int = option(
        0, "static landmarks that, once this many measure it, self-calibrate the detector's "
        "depth scale from the poses (0: labels keep the detector's scale)", ge=0, le=1000,
    )  # fmt: skip
    depth_scale_method: str = option(
        "triangulation", "how a landmark measures the depth scale: 'triangulation' (detected "
        "distances vs. 2D box centres triangulated over the views) or 'travel' (detected "
        "positions regressed on the camera's travel: a pure factor only)",
        choices=("triangulation", "travel"),
    )  # fmt: skip
    depth_scale_sigma: float = option(
        0.075, "with 'triangulation': the relative distance σ a landmark may have", gt=0.0, le=10.0
    )
    depth_scale_travel: float = option(
        2.0, "with 'travel': the metres of RMS camera travel a landmark needs", gt=0.0, le=1000.0
    )
    score_scale_landmarks: int = option(
        3, "established landmarks (labels.min_observations inliers) that, once this many "
        "exist, scale the label policy's score thresholds down to the drive's own scores "
        "(mapping.labels.score_scale; 0: the thresholds stay as given)", ge=0, le=1000,
    )  # fmt: skip
    score_reference: float = option(
        0.85, "the drive's top score (the upper quartile of the established landmarks' best "
        "scores) below which the thresholds are scaled by top score / this", gt=0.0, le=1.0,
    )  # fmt: skip
    road_heading_prior: bool = option(
        False, "a parked car that lines up with the road (along or across the camera's travel "
        "near it, calibrated on the drive: mapping.labels.road_heading) heads along the road, vouched "
        "for",
    )  # fmt: skip
    road_heading_posterior: float = option(
        0.8, "the posterior of lining up with the road a parked car needs",
        ge=0.0, le=1.0,
    )  # fmt: skip
    road_heading_front_back: float = option(
        0.9, "the score-weighted share of a parked car's views that must read the "
        "same end as its front for the prior to vouch for it", ge=0.0, le=1.0,
    )  # fmt: skip
    road_heading_landmarks: int = option(
        5, "parked cars with a direction of travel the drive needs to calibrate "
        "the prior (fewer: no prior)", ge=1, le=1000,
    )  # fmt: skip


@dataclass(frozen=True)
class MapConfig:
    """Settings of the landmark map, by group (JSON round-trip via :meth:`as_dict` /
    :meth:`from_dict`, which also reads the old flat form).

    Raises:
        ValueError: naming the field (``group.field``), for a value of the wrong type or out
            of its bounds.
    """

    association: AssociationOptions = field(default_factory=AssociationOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    motion: MotionOptions = field(default_factory=MotionOptions)
    existence: ExistenceOptions = field(default_factory=ExistenceOptions)
    labels: LabelOptions = field(default_factory=LabelOptions)
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)

    def __post_init__(self) -> None:
        for name, kind in GROUPS.items():
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name}: expected {kind.__name__}, got {getattr(self, name)!r}")

    def as_dict(self) -> dict:
        # Each map delta carries it: built once (the config is frozen), copied per call.
        cached = self.__dict__.get("_as_dict")
        if cached is None:
            cached = {name: getattr(self, name).as_dict() for name in GROUPS}
            object.__setattr__(self, "_as_dict", cached)
        out = {name: dict(values) for name, values in cached.items()}
        out["association"]["classes"] = list(out["association"]["classes"])
        return out

    @classmethod
    def from_dict(cls, data: dict) -> MapConfig:
        """A config from its JSON form: groups (``{"labels": {"min_observations": 3}}``),
        old flat names (``{"min_observations": 3}``, see :data:`FLAT_NAMES`), or both; what
        is not given keeps its default."""
        return cls().updated(data)

    def updated(self, data: dict) -> MapConfig:
        """This config with the fields ``data`` gives (as in :meth:`from_dict`) changed."""
        changes = grouped(data)
        unknown = sorted(
            f"{group}.{name}"
            for group, values in changes.items()
            if group in GROUPS
            for name in values
            if name not in GROUPS[group]._names()
        )
        unknown += sorted(group for group in changes if group not in GROUPS)
        if unknown:
            raise ValueError(f"MapConfig: unknown fields {sorted(unknown)}")
        groups = {}
        for name in GROUPS:
            current = getattr(self, name)
            try:  # replace() runs the group's checks on the new values
                groups[name] = replace(current, **changes[name]) if name in changes else current
            except ValueError as exc:
                raise ValueError(f"{name}.{exc}") from None
        return MapConfig(**groups)


def grouped(data: dict) -> dict[str, Any]:
    """``data`` (groups, old flat names of :data:`FLAT_NAMES`, or both) in the grouped form:
    each flat name moved into its group. Other keys are left as they are.

    Raises:
        ValueError: ``data`` or a group in it is no object, or a field is given twice.
    """
    if not isinstance(data, dict):
        raise ValueError(f"MapConfig: expected an object, got {data!r}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key in GROUPS and not isinstance(value, dict):
            raise ValueError(f"{key}: expected an object of {key} options, got {value!r}")
        if key not in FLAT_NAMES:
            out[key] = dict(value) if key in GROUPS else value
    for key, value in data.items():
        if key in FLAT_NAMES:
            group, name = FLAT_NAMES[key]
            nested = out.setdefault(group, {})
            if name in nested:
                raise ValueError(f"{group}.{name}: given twice (as {key} and {group}.{name})")
            nested[name] = value
    return out


GROUPS: dict[str, type[_Group]] = {
    "association": AssociationOptions,
    "fusion": FusionOptions,
    "motion": MotionOptions,
    "existence": ExistenceOptions,
    "labels": LabelOptions,
    "calibration": CalibrationOptions,
}

# The old flat names that are not their field's name in its group.
_RENAMED = {
    "min_obs_motion": ("motion", "min_observations"),
    "motion_min_displacement": ("motion", "min_displacement"),
    "motion_scale_tolerance": ("motion", "scale_tolerance"),
    "motion_z": ("motion", "z"),
    "moving_policy": ("motion", "policy"),
    "moving_window": ("motion", "window"),
    "moving_max_gap": ("motion", "max_gap"),
    "motion_heading": ("motion", "heading"),
    "motion_heading_sigma_deg": ("motion", "heading_sigma_deg"),
    "motion_heading_min_ratio": ("motion", "heading_min_ratio"),
    "existence_labels": ("existence", "enabled"),
    "existence_threshold": ("existence", "threshold"),
    "existence_window": ("existence", "window"),
    "existence_prior_strength": ("existence", "prior_strength"),
}


def _flat_names() -> dict[str, tuple[str, str]]:
    renamed = {place: old for old, place in _RENAMED.items()}
    out = {}
    for group, kind in GROUPS.items():
        for name in kind._names():
            old = renamed.get((group, name), name)
            if old in out:
                raise AssertionError(f"two fields answer to the flat name {old}")
            out[old] = (group, name)
    return out


# Every field's name in the old flat MapConfig → (group, field).
FLAT_NAMES: dict[str, tuple[str, str]] = _flat_names()


def option_specs(group: type) -> list[tuple[str, Any, Any, OptionSpec]]:
    """(name, type, default, spec) of every field of one option group, in declaration order."""
    hints = typing.get_type_hints(group)
    out = []
    for f in fields(group):
        default = f.default_factory() if callable(f.default_factory) else f.default
        out.append((f.name, hints[f.name], default, f.metadata["spec"]))
    return out


def _checked(name: str, value: Any, kind: Any, spec: OptionSpec) -> Any:
    """``value`` checked against the field's type and spec (numbers normalised)."""
    optional = isinstance(kind, types.UnionType) and type(None) in typing.get_args(kind)
    if optional:
        if value is None:
            return None
        kind = next(a for a in typing.get_args(kind) if a is not type(None))
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{name}: expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name}: expected an integer, got {value!r}")
        _check_bounds(name, value, spec)
        return int(value)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        _check_bounds(name, value, spec)
        return float(value)
    if kind is str:
        if not isinstance(value, str) or (spec.choices and value not in spec.choices):
            raise ValueError(f"{name}: expected one of {list(spec.choices or ())}, got {value!r}")
        return value
    # tuple[str, ...]: a list of names; a bare string is no list of names.
    if isinstance(value, str) or not isinstance(value, list | tuple):
        raise ValueError(f"{name}: expected a list of names, got {value!r}")
    if not value:
        raise ValueError(f"{name}: expected at least one name, got none")
    if not all(isinstance(v, str) and 0 < len(v) <= 64 for v in value):
        raise ValueError(f"{name}: expected names of 1 to 64 characters, got {list(value)!r}")
    if spec.max_items is not None and len(value) > spec.max_items:
        raise ValueError(f"{name}: expected at most {spec.max_items} names, got {len(value)}")
    return tuple(value)


def _check_bounds(name: str, value: float, spec: OptionSpec) -> None:
    if spec.gt is not None and not value > spec.gt:
        raise ValueError(f"{name}: expected > {spec.gt:g}, got {value!r}")
    if spec.ge is not None and not value >= spec.ge:
        raise ValueError(f"{name}: expected ≥ {spec.ge:g}, got {value!r}")
    if spec.le is not None and not value <= spec.le:
        raise ValueError(f"{name}: expected ≤ {spec.le:g}, got {value!r}")
