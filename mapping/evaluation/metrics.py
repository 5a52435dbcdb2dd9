"""The paper's evaluation: detection matching, depth and viewpoint errors, per-interval tables.

One module for every consumer — the relabel benchmark (label quality), ``selfsup3d eval``
(the detector) and the self-training experiment — so the numbers are comparable.

Protocol (KITTI-style):

* Predictions are matched to ground truth per frame, greedily in descending score, by 2D IoU
  ≥ ``iou_threshold`` (0.5 for cars by default).
* Ground truth that counts ("care"): class in ``classes`` and inside the difficulty filter
  (:data:`MODERATE`: box height ≥ 25 px, occlusion ≤ 2, truncation ≤ 0.5; KITTI tracking
  labels give truncation as a level, read in :mod:`mapping.evaluation.kitti_sets`). Other ground
  truth — other classes such as Van, cars outside the filter, and ``DontCare`` regions — is
  "ignored": a prediction that overlaps it is neither a true nor a false positive (for
  DontCare the overlap is intersection over the prediction's area, as in the KITTI devkit).
  A prediction shorter than the minimum height that matches nothing is ignored too.
* Depth errors use ``location[2]`` (z of the box's bottom centre) of each matched pair;
  viewpoint errors use ``alpha``: the absolute angle difference wrapped to [0, π], over the
  matched pairs whose headings are both known (a map label may carry
  :data:`mapping.contracts.detections.UNKNOWN_ALPHA`); ``viewpoint["count"]`` says how many.
* AP is the area under the precision/recall curve sampled at 40 recall points (KITTI R40).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from mapping.contracts.detections import Detection, heading_known
from mapping.geometry.boxes import iou_2d
from mapping.geometry.transforms import wrap_angle

__all__ = [
    "DEPTH_BINS",
    "EASY",
    "KITTI_MODERATE",
    "MODERATE",
    "Difficulty",
    "Evaluation",
    "FrameMatch",
    "association_purity",
    "average_precision",
    "depth_metrics",
    "evaluate",
    "intersection_over_first",
    "match_frame",
    "viewpoint_errors",
    "viewpoint_metrics",
]

# Depth intervals of the per-interval tables, metres: 0–10, 10–20, ..., 50+.
DEPTH_BINS: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, math.inf)


@dataclass(frozen=True)
class Difficulty:
    """Which ground-truth boxes count (KITTI difficulty levels)."""

    min_height: float = 25.0  # minimum 2D box height, pixels
    max_occluded: int = 2  # maximum KITTI occlusion level (0..3)
    # Maximum truncation: a fraction; a level on KITTI tracking labels (evaluation.kitti_sets).
    max_truncated: float = 0.5

    def admits(self, det: Detection) -> bool:
        return (
            det.height_px >= self.min_height
            and 0 <= det.occluded <= self.max_occluded
            and det.truncated <= self.max_truncated
        )


EASY = Difficulty(min_height=40.0, max_occluded=0, max_truncated=0.15)
# The KITTI devkit's own "moderate" level.
KITTI_MODERATE = Difficulty(min_height=25.0, max_occluded=1, max_truncated=0.30)
# The project's evaluated set ("moderate" in the issues): KITTI's moderate height threshold
# with occlusion up to 2 and truncation up to 0.5 (the devkit's "hard" occlusion/truncation).
MODERATE = Difficulty(min_height=25.0, max_occluded=2, max_truncated=0.5)


@dataclass
class FrameMatch:
    """Result of matching one frame's predictions to its ground truth.

    Attributes:
        matches: (pred index, gt index, IoU) for every true positive.
        false_positives: indices of predictions that match nothing (and are not ignored).
        ignored: indices of predictions that overlap ignored ground truth or are too small.
        missed: indices of care ground truth that no prediction matched.
        care: indices of the ground truth that counts.
    """

    matches: list[tuple[int, int, float]] = field(default_factory=list)
    false_positives: list[int] = field(default_factory=list)
    ignored: list[int] = field(default_factory=list)
    missed: list[int] = field(default_factory=list)
    care: list[int] = field(default_factory=list)


def intersection_over_first(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(A, B) the share of each box of ``boxes_a`` that each box of ``boxes_b`` covers (how
    much of a label lies in a DontCare region)."""
    ix1 = np.maximum(boxes_a[:, None, 0], boxes_b[None, :, 0])
    iy1 = np.maximum(boxes_a[:, None, 1], boxes_b[None, :, 1])
    ix2 = np.minimum(boxes_a[:, None, 2], boxes_b[None, :, 2])
    iy2 = np.minimum(boxes_a[:, None, 3], boxes_b[None, :, 3])
    inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
    area = np.clip((boxes_a[:, 2] - boxes_a[:, 0]) * (boxes_a[:, 3] - boxes_a[:, 1]), 1e-9, None)
    return inter / area[:, None]


def match_frame(
    preds: Sequence[Detection],
    gts: Sequence[Detection],
    iou_threshold: float = 0.5,
    difficulty: Difficulty = MODERATE,
    classes: tuple[str, ...] = ("Car",),
) -> FrameMatch:
    """Matches one frame's predictions (of ``classes``) to its ground truth (see module doc)."""
    result = FrameMatch()
    pred_idx = [i for i, p in enumerate(preds) if p.type in classes]
    care = [j for j, g in enumerate(gts) if g.type in classes and difficulty.admits(g)]
    ignore = [j for j, g in enumerate(gts) if j not in set(care) and g.type != "DontCare"]
    dontcare = [j for j, g in enumerate(gts) if g.type == "DontCare"]
    result.care = care
    if not pred_idx:
        result.missed = list(care)
        return result

    def boxes(dets: Sequence[Detection], idx: list[int]) -> np.ndarray:
        return np.array([dets[i].bbox for i in idx], dtype=np.float64).reshape(-1, 4)

    pred_boxes = boxes(preds, pred_idx)
    iou_care = iou_2d(pred_boxes, boxes(gts, care))
    iou_ignore = iou_2d(pred_boxes, boxes(gts, ignore))
    over_dontcare = intersection_over_first(pred_boxes, boxes(gts, dontcare))
    order = sorted(range(len(pred_idx)), key=lambda k: -(preds[pred_idx[k]].score or 0.0))
    taken = np.zeros(len(care), dtype=bool)
    for k in order:
        i = pred_idx[k]
        candidates = np.where(~taken & (iou_care[k] >= iou_threshold))[0]
        if candidates.size:
            c = candidates[np.argmax(iou_care[k, candidates])]
            taken[c] = True
            result.matches.append((i, care[c], float(iou_care[k, c])))
        elif (
            (iou_ignore[k] >= iou_threshold).any()
            or (over_dontcare[k] >= 0.5).any()
            or preds[i].height_px < difficulty.min_height
        ):
            result.ignored.append(i)
        else:
            result.false_positives.append(i)
    result.missed = [care[c] for c in np.where(~taken)[0]]
    return result


def depth_metrics(pred_z: np.ndarray, gt_z: np.ndarray) -> dict[str, float]:
    """The paper's depth table over matched pairs.

    Args:
        pred_z, gt_z: (N,) predicted and true depths, metres (> 0).

    Returns:
        ``delta_1.25`` (fraction with max(p/g, g/p) < 1.25), ``abs_rel``, ``sq_rel`` (m),
        ``rmse`` (m), ``rmse_log``, and ``count``. NaN values (but count 0) when N = 0.
    """
    p = np.clip(np.asarray(pred_z, dtype=np.float64), 1e-3, None)
    g = np.clip(np.asarray(gt_z, dtype=np.float64), 1e-3, None)
    if p.shape != g.shape or p.ndim != 1:
        raise ValueError(f"pred_z, gt_z: expected equal (N,) shapes, got {p.shape}, {g.shape}")
    if p.size == 0:
        nan = float("nan")
        keys = ("delta_1.25", "abs_rel", "sq_rel", "rmse", "rmse_log")
        return {**dict.fromkeys(keys, nan), "count": 0}
    err = p - g
    return {
        "delta_1.25": float(np.mean(np.maximum(p / g, g / p) < 1.25)),
        "abs_rel": float(np.mean(np.abs(err) / g)),
        "sq_rel": float(np.mean(err**2 / g)),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        "count": int(p.size),
    }


def viewpoint_metrics(pred_alpha: np.ndarray, gt_alpha: np.ndarray) -> dict[str, float]:
    """The paper's viewpoint table: ``acc_pi_4``, ``acc_pi_6``, ``med_err_deg``, ``count``,
    over the pairs whose headings are both known (``count`` of them); and, to tell a wrong
    heading from a car read front to back, ``med_err_folded_deg`` (the median of
    min(e, π − e): the error of the car's axis, front and back alike) and ``flip_rate`` (the
    share of errors beyond π / 2)."""
    p = np.asarray(pred_alpha, dtype=np.float64)
    g = np.asarray(gt_alpha, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 1:
        raise ValueError(
            f"pred_alpha, gt_alpha: expected equal (N,) shapes, got {p.shape}, {g.shape}"
        )
    err = viewpoint_errors(p, g)
    err = err[np.isfinite(err)]
    if err.size == 0:
        nan = float("nan")
        return {"acc_pi_4": nan, "acc_pi_6": nan, "med_err_deg": nan,
                "med_err_folded_deg": nan, "flip_rate": nan, "count": 0}  # fmt: skip
    return {
        "acc_pi_4": float(np.mean(err < np.pi / 4)),
        "acc_pi_6": float(np.mean(err < np.pi / 6)),
        "med_err_deg": float(np.degrees(np.median(err))),
        "med_err_folded_deg": float(np.degrees(np.median(np.minimum(err, np.pi - err)))),
        "flip_rate": float(np.mean(err > np.pi / 2)),
        "count": int(err.size),
    }


def viewpoint_errors(pred_alpha: np.ndarray, gt_alpha: np.ndarray) -> np.ndarray:
    """|pred − gt| wrapped to [0, π] radians per pair; NaN where either heading is unknown."""
    p = np.asarray(pred_alpha, dtype=np.float64)
    g = np.asarray(gt_alpha, dtype=np.float64)
    return np.where(heading_known(p) & heading_known(g), np.abs(wrap_angle(p - g)), np.nan)


def average_precision(
    scores: np.ndarray, is_tp: np.ndarray, n_gt: int, recall_points: int = 40
) -> float:
    """Interpolated AP over ``recall_points`` equally spaced recalls (KITTI R40 by default).

    Args:
        scores: (N,) prediction scores (true and false positives only; ignored ones removed).
        is_tp: (N,) bool.
        n_gt: number of ground-truth objects that count.
    """
    scores = np.asarray(scores, dtype=np.float64)
    is_tp = np.asarray(is_tp, dtype=bool)
    if n_gt <= 0:
        return float("nan")
    if scores.size == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(is_tp[order])
    fp = np.cumsum(~is_tp[order])
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1)
    # Interpolate: precision at recall r is the max precision at any recall ≥ r.
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    total = 0.0
    for r in np.linspace(1.0 / recall_points, 1.0, recall_points):
        reached = np.where(recall >= r - 1e-12)[0]
        total += envelope[reached[0]] if reached.size else 0.0
    return float(total / recall_points)


def _interval_label(lo: float, hi: float) -> str:
    return f"{lo:.0f}+" if math.isinf(hi) else f"{lo:.0f}-{hi:.0f}"


@dataclass
class Evaluation:
    """Aggregated results; ``as_dict()`` for JSON, ``markdown()`` for people."""

    n_frames: int
    n_gt: int
    n_pred: int
    tp: int
    fp: int
    ap: float
    recall: float
    precision: float
    depth: dict[str, float]
    viewpoint: dict[str, float]
    per_interval: list[dict[str, float | str]]
    groups: dict[str, dict[str, float]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "n_frames": self.n_frames,
            "n_gt": self.n_gt,
            "n_pred": self.n_pred,
            "tp": self.tp,
            "fp": self.fp,
            "ap": self.ap,
            "recall": self.recall,
            "precision": self.precision,
            "depth": dict(self.depth),
            "viewpoint": dict(self.viewpoint),
            "per_interval": [dict(row) for row in self.per_interval],
            "groups": {k: dict(v) for k, v in self.groups.items()},
        }

    def markdown(self, title: str = "Evaluation") -> str:
        """Detection, depth, viewpoint and per-interval tables as markdown."""
        d, v = self.depth, self.viewpoint
        lines = [
            f"### {title}",
            "",
            "| frames | GT | pred | TP | FP | recall | precision | AP |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|",
            f"| {self.n_frames} | {self.n_gt} | {self.n_pred} | {self.tp} | {self.fp} | "
            f"{self.recall:.3f} | {self.precision:.3f} | {self.ap:.3f} |",
            "",
            "| δ<1.25 ↑ | AbsRel ↓ | SqRel ↓ | RMSE ↓ | RMSElog ↓ | Acc_π/4 ↑ | Acc_π/6 ↑ | "
            "MedErr (°) ↓ |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|",
            f"| {d['delta_1.25']:.3f} | {d['abs_rel']:.3f} | {d['sq_rel']:.3f} | "
            f"{d['rmse']:.3f} | {d['rmse_log']:.3f} | {v['acc_pi_4']:.3f} | "
            f"{v['acc_pi_6']:.3f} | {v['med_err_deg']:.1f} |",
            "",
            "| depth (m) | GT | recall | δ<1.25 | AbsRel | SqRel | RMSE | RMSElog | Acc_π/4 | "
            "Acc_π/6 | MedErr (°) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for row in self.per_interval:
            lines.append(
                f"| {row['interval']} | {row['n_gt']} | {row['recall']:.3f} | "
                f"{row['delta_1.25']:.3f} | {row['abs_rel']:.3f} | {row['sq_rel']:.3f} | "
                f"{row['rmse']:.3f} | {row['rmse_log']:.3f} | {row['acc_pi_4']:.3f} | "
                f"{row['acc_pi_6']:.3f} | {row['med_err_deg']:.1f} |"
            )
        if self.groups:
            lines += ["", "| group | GT | recall | TP |", "|---|---:|---:|---:|"]
            for name, g in sorted(self.groups.items()):
                lines.append(f"| {name} | {g['n_gt']} | {g['recall']:.3f} | {g['tp']} |")
        return "\n".join(lines) + "\n"


def evaluate(
    frames: Iterable[tuple[Sequence[Detection], Sequence[Detection]]],
    iou_threshold: float = 0.5,
    difficulty: Difficulty = MODERATE,
    classes: tuple[str, ...] = ("Car",),
    group_of: Callable[[Detection], str] | None = None,
    depth_bins: Sequence[float] = DEPTH_BINS,
) -> Evaluation:
    """Evaluates (predictions, ground truth) pairs, one pair per frame.

    Args:
        frames: iterable of (predictions, ground truth) per frame.
        iou_threshold: 2D IoU for a match.
        difficulty: which ground truth counts.
        classes: classes evaluated.
        group_of: optional ground truth → group name (for example "static"/"moving"); the
            result then has recall per group.
        depth_bins: interval edges for the per-interval table (by ground-truth depth).
    """
    scores, is_tp = [], []
    pz, gz, pa, ga = [], [], [], []
    care_depths: list[float] = []
    n_frames = n_gt = n_pred = 0
    group_gt: Counter[str] = Counter()
    group_tp: Counter[str] = Counter()
    for preds, gts in frames:
        n_frames += 1
        m = match_frame(preds, gts, iou_threshold, difficulty, classes)
        n_gt += len(m.care)
        n_pred += len(m.matches) + len(m.false_positives)
        care_depths += [gts[j].depth for j in m.care]
        for i, j, _ in m.matches:
            scores.append(preds[i].score or 0.0)
            is_tp.append(True)
            pz.append(preds[i].depth)
            gz.append(gts[j].depth)
            pa.append(preds[i].alpha)
            ga.append(gts[j].alpha)
        for i in m.false_positives:
            scores.append(preds[i].score or 0.0)
            is_tp.append(False)
        if group_of is not None:
            for j in m.care:
                group_gt[group_of(gts[j])] += 1
            for _, j, _ in m.matches:
                group_tp[group_of(gts[j])] += 1
    tp = int(np.sum(is_tp))
    fp = len(is_tp) - tp
    pz_a, gz_a, pa_a, ga_a = (np.array(x, dtype=np.float64) for x in (pz, gz, pa, ga))
    care_a = np.array(care_depths, dtype=np.float64)
    per_interval = _per_interval(pz_a, gz_a, pa_a, ga_a, care_a, depth_bins)
    groups = {
        name: {
            "n_gt": group_gt[name],
            "tp": group_tp[name],
            "recall": group_tp[name] / group_gt[name] if group_gt[name] else float("nan"),
        }
        for name in sorted(group_gt)
    }
    return Evaluation(
        n_frames=n_frames,
        n_gt=n_gt,
        n_pred=n_pred,
        tp=tp,
        fp=fp,
        ap=average_precision(np.array(scores), np.array(is_tp, dtype=bool), n_gt),
        recall=tp / n_gt if n_gt else float("nan"),
        precision=tp / (tp + fp) if tp + fp else float("nan"),
        depth=depth_metrics(pz_a, gz_a),
        viewpoint=viewpoint_metrics(pa_a, ga_a),
        per_interval=per_interval,
        groups=groups,
    )


def _per_interval(
    pz: np.ndarray,
    gz: np.ndarray,
    pa: np.ndarray,
    ga: np.ndarray,
    care_depths: np.ndarray,
    depth_bins: Sequence[float],
) -> list[dict[str, float | str]]:
    """Recall, depth and viewpoint metrics of the matches per ground-truth depth interval."""
    rows: list[dict[str, float | str]] = []
    for lo, hi in itertools.pairwise(depth_bins):
        sel = (gz >= lo) & (gz < hi)
        n_bin = int(np.sum((care_depths >= lo) & (care_depths < hi)))
        row: dict[str, float | str] = {"interval": _interval_label(lo, hi), "n_gt": n_bin}
        row["recall"] = float(sel.sum() / n_bin) if n_bin else float("nan")
        row.update(depth_metrics(pz[sel], gz[sel]))
        vp = viewpoint_metrics(pa[sel], ga[sel])
        row.update({k: val for k, val in vp.items() if k != "count"})
        rows.append(row)
    return rows


def association_purity(assignments: Iterable[tuple[int, int]]) -> float:
    """How cleanly landmarks correspond to ground-truth tracks.

    Args:
        assignments: (landmark id, ground-truth track id) for every observation (or label)
            matched to ground truth.

    Returns:
        Fraction of pairs whose track is their landmark's majority track (1.0 = every landmark
        saw a single object). NaN for no pairs.
    """
    per_landmark: defaultdict[int, Counter[int]] = defaultdict(Counter)
    total = 0
    for landmark, track in assignments:
        per_landmark[landmark][track] += 1
        total += 1
    if total == 0:
        return float("nan")
    return sum(c.most_common(1)[0][1] for c in per_landmark.values()) / total
