"""A landmark as JSON: its record (observations and descriptors as base64, fused values as
lists), a partial record that carries only the rows a receiver lacks, and its summary.

:func:`to_record` / :func:`from_record` round-trip a :class:`~mapping.map.landmark.Landmark`
exactly; the map's state (:mod:`mapping.map.state`) is made of them. A map delta's landmark
part (:mod:`mapping.map.delta`) holds the record without its rows (:func:`fused_fields`) and
the rows apart, as an array (:func:`from_fields` takes both). :func:`summary` is the landmark
as the API shows it.
"""

from __future__ import annotations

import base64
import math

import numpy as np

from mapping.map.estimate import Estimate
from mapping.map.landmark import Landmark
from mapping.map.observations import LEGACY_COLUMNS, N_COLUMNS, OBS

__all__ = [
    "decode_array",
    "encode_array",
    "from_fields",
    "from_record",
    "fused_fields",
    "obs_width",
    "summary",
    "to_record",
    "widened",
]


def encode_array(array: np.ndarray, dtype: str) -> str:
    """Base64 of the little-endian bytes of ``array`` as ``dtype``."""
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def decode_array(text: str, dtype: str, width: int) -> np.ndarray:
    """Inverse of :func:`encode_array` → (N, width)."""
    return np.frombuffer(base64.b64decode(text), dtype=dtype).reshape(-1, width).copy()


def summary(lm: Landmark) -> dict:
    """JSON-ready description of the fused landmark (world frame)."""
    yaw = math.atan2(-lm.R[2, 0], lm.R[0, 0])
    frames = lm.observed_frames
    return {
        "id": lm.id,
        "type": lm.type,
        "status": lm.status,
        "location_world": lm.location.tolist(),
        "R_world_obj": lm.R.ravel().tolist(),
        "yaw_world": yaw,
        "dims": lm.dims.tolist(),
        "velocity_world_per_frame": lm.velocity.tolist(),
        "n_obs": lm.n_obs,
        "n_inliers": lm.n_inliers,
        "quality": lm.quality,
        "best_score": lm.best_score,
        "agreement": lm.agreement,
        "frames": [int(frames[0]), int(frames[-1])] if lm.n_obs else [],
    }


def fused_fields(lm: Landmark) -> dict:
    """The landmark's record without its observation rows: its type, fused values and
    descriptors (what :func:`to_record` holds besides ``"obs"``), in the same order."""
    return {"id": lm.id, "type": lm.type, **_fused(lm)}


def _fused(lm: Landmark) -> dict:
    return {
        "obs_columns": N_COLUMNS,
        "descriptors": encode_array(lm.descriptors, "u1"),
        "status": lm.status,
        "location": lm.location.tolist(),
        "R": lm.R.ravel().tolist(),
        "dims": lm.dims.tolist(),
        "anchor": lm.anchor.tolist(),
        "velocity": lm.velocity.tolist(),
        "n_inliers": lm.n_inliers,
        "quality": lm.quality,
        "best_score": lm.best_score,
        "agreement": lm.agreement,
        "mean_depth": lm.mean_depth,
        "speed_bound": None if math.isinf(lm.speed_bound) else lm.speed_bound,
    }


def to_record(lm: Landmark, obs_from: int = 0) -> dict:
    """The landmark's state.

    Args:
        lm: the landmark.
        obs_from: 0 (the default): complete, every observation row. ``k`` > 0: only the rows
            from ``k`` on, and ``"obs_from": k``; for a receiver that holds this landmark's
            first ``k`` rows already (:func:`from_record` with ``held``), so that a landmark
            observed in thousands of frames costs each new frame its new rows, not all of
            them.
    """
    if not 0 <= obs_from <= len(lm.obs):
        raise ValueError(f"obs_from: expected 0..{len(lm.obs)}, got {obs_from}")
    partial = {"obs_from": int(obs_from)} if obs_from else {}
    return {
        "id": lm.id,
        "type": lm.type,
        "obs": encode_array(lm.obs[obs_from:], "<f8"),
        **partial,
        **_fused(lm),
    }


def obs_width(data: dict) -> int:
    """How many columns the observation rows of a record (or of its fused fields) have:
    :data:`~mapping.map.observations.N_COLUMNS`, or fewer for one saved before the box
    columns.

    Raises:
        ValueError: a width this code does not read.
    """
    width = int(data.get("obs_columns", LEGACY_COLUMNS))
    if width not in (N_COLUMNS, LEGACY_COLUMNS):
        raise ValueError(f"landmark {data.get('id')}: obs_columns {width} is not supported")
    return width


def widened(obs: np.ndarray) -> np.ndarray:
    """Observation rows as wide as this code's (the columns added since: NaN)."""
    if obs.shape[1] < N_COLUMNS:
        obs = np.hstack([obs, np.full((len(obs), N_COLUMNS - obs.shape[1]), np.nan)])
    return obs


def from_record(data: dict, held: Landmark | None = None) -> Landmark:
    """Inverse of :func:`to_record`.

    Args:
        data: a :func:`to_record` dict.
        held: this landmark as the receiver holds it; needed for a partial ``data``
            (``"obs_from": k``), whose observations are ``held``'s first ``k`` rows and then
            its own.

    Raises:
        ValueError: unsupported columns, or a partial ``data`` that ``held`` cannot complete.
    """
    obs = widened(decode_array(data["obs"], "<f8", obs_width(data)))
    return from_fields(data, obs, int(data.get("obs_from", 0)), held)


def from_fields(
    data: dict, obs: np.ndarray, obs_from: int = 0, held: Landmark | None = None
) -> Landmark:
    """A landmark from its fused fields (:func:`fused_fields`, or a whole record) and its
    observation rows from ``obs_from`` on (``obs``, :data:`~mapping.map.observations.N_COLUMNS`
    wide; ``held``'s first ``obs_from`` rows come before them).

    Rows saved narrower than this code's (``"obs_columns"``) count as not stored yet: the
    next delta of such a landmark carries all its rows, in the current width, so that none of
    the narrower rows is ever continued by wider ones.

    Raises:
        ValueError: a partial landmark (``obs_from`` > 0) that ``held`` cannot complete.
    """
    lm = Landmark(int(data["id"]), data["type"])
    if obs_from:
        if held is None or held.id != lm.id or len(held.obs) < obs_from:
            have = "none" if held is None else f"{len(held.obs)} rows of {held.id}"
            raise ValueError(
                f"landmark {lm.id}: its observations continue from row {obs_from}, "
                f"but the map holds {have}"
            )
        obs = np.vstack([held.obs[:obs_from], obs])
    # Maps saved before best_score existed: the best score of all observations.
    best = data.get("best_score")
    bound = data.get("speed_bound")
    estimate = Estimate(
        status=data["status"],
        location=np.array(data["location"], dtype=np.float64),
        R=np.array(data["R"], dtype=np.float64).reshape(3, 3),
        dims=np.array(data["dims"], dtype=np.float64),
        anchor=np.array(data["anchor"], dtype=np.float64),
        velocity=np.array(data["velocity"], dtype=np.float64),
        n_inliers=int(data["n_inliers"]),
        quality=float(data["quality"]),
        best_score=float(best)
        if best is not None
        else float(obs[:, OBS["score"]].max(initial=0.0)),
        agreement=float(data["agreement"]),
        mean_depth=float(data["mean_depth"]),
        mean_frame=float(obs[:, OBS["frame"]].mean()) if len(obs) else 0.0,
        speed_bound=math.inf if bound is None else float(bound),
    )
    lm.load(obs, decode_array(data["descriptors"], "u1", 32), estimate)
    if obs_width(data) < N_COLUMNS:
        lm.obs_stored = 0
    return lm
