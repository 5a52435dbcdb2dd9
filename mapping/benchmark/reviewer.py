"""A simulated reviewer who knows the ground truth: the fewest corrections it finds, made through
the review API, that bring a drive's labels to a target quality (the review-effort benchmark,
``bench/review_effort.py``; the from-scratch baselines it is compared with:
:mod:`mapping.benchmark.keyframes`).

It is greedy by predicted gain per correction toward recall ≥ 0.95 at precision ≥ 0.99 (2D IoU
≥ 0.7, every car in view): each round it lists plans (pin a parked car, world keyframes, add,
delete, merge, split, trim), predicts from the labels the service answered and the service's
documented rules (:mod:`mapping.review`) how each changes the true and false positives, makes
the best, reads the labels back, and repeats; a plan that changed nothing is not made again.
The full definitions, which the benchmark's figures rest on, are in ``bench/RESULTS.md``
("The simulated reviewer"). What it needs of the service is :class:`ReviewService`
(``all_labels`` and ``correct``), which :class:`service.client.Client` satisfies; mapping
imports nothing of the service.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, Protocol, overload

import numpy as np

from mapping.benchmark.keyframes import (
    GroundTruthTrack,
    ground_truth_tracks,
    interpolate_world_boxes,
    project_world_boxes,
)
from mapping.contracts.detections import Detection
from mapping.evaluation.kitti_sets import ALL_IN_VIEW
from mapping.evaluation.metrics import Difficulty, intersection_over_first
from mapping.geometry.boxes import iou_2d, paired_iou
from mapping.geometry.reprojection import exact_coverage, occlusion_coverage
from mapping.geometry.transforms import rot_y

__all__ = [
    "OPS",
    "MadeCorrection",
    "ReviewOutcome",
    "ReviewService",
    "Reviewer",
    "Target",
    "count_frame",
]

OPS = ("set_box", "add", "delete", "merge", "split", "set_motion", "trim", "hide")
_NEW = -1  # a step's landmark: the car the plan's add or split made
_SERVES_IOU = 0.5  # a label this close to a ground-truth car is that car's (which car serves it)
_DONTCARE_OVERLAP = 0.5  # as metrics.match_frame
# A deleted parked car's box keeps machine labels this close off (the service's), of the
# landmarks not taken for moving that no correction touched.
_DELETED_IOU = 0.5


class ReviewService(Protocol):
    """What the reviewer calls (:class:`service.client.Client` has both)."""

    def all_labels(
        self, session_id: str, first: int = 0, last: int | None = None
    ) -> dict[str, Any]: ...

    def correct(
        self, session_id: str, op: str, revision: int, reviewer: str, **fields: Any
    ) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Target:
    """The end quality: recall ≥ ``recall`` at precision ≥ ``precision``, 2D IoU ≥ ``iou``, on
    the ground truth ``difficulty`` admits."""

    recall: float = 0.95
    precision: float = 0.99
    iou: float = 0.7
    difficulty: Difficulty = ALL_IN_VIEW.difficulty

    def distance(self, tp: float, fp: float, scored: int) -> float:
        """How far (TP, FP) is from the target, in labels: missing TPs plus excess FPs."""
        allowed = tp * (1.0 - self.precision) / self.precision
        return max(0.0, self.recall * scored - tp) + max(0.0, fp - allowed)

    @property
    def fp_weight(self) -> float:
        """What one false positive weighs against one missed car: the misses the target
        allows over the false positives it allows (≈ 5 at 0.95 / 0.99)."""
        return (1.0 - self.recall) / ((1.0 - self.precision) / self.precision * self.recall)

    def reached(self, tp: int, fp: int, scored: int) -> bool:
        recall = tp / scored if scored else 1.0
        precision = tp / (tp + fp) if tp + fp else 1.0
        return recall >= self.recall and precision >= self.precision


@dataclass(frozen=True)
class MadeCorrection:
    """One correction made: its op and fields, the ground-truth car it was for (None: a false
    car's), that car's group ("static" or "moving"), the plan it was part of."""

    op: str
    fields: dict[str, Any]
    track: int | None
    group: str
    plan: str
    gain: float  # the plan's predicted gain per correction when it was chosen


@dataclass
class ReviewOutcome:
    """What a review did: its corrections, and (TP, FP, scored) before and after."""

    corrections: list[MadeCorrection]
    start: tuple[int, int, int]
    end: tuple[int, int, int]
    reached: bool
    stopped: str  # why it stopped: "target", "no gain", "limit"
    # Per plan made: its kind, ground-truth car, corrections, predicted and actual (ΔTP, ΔFP).
    plans: list[dict[str, Any]] = field(default_factory=list)

    def by_op(self, group: str | None = None) -> Counter[str]:
        """Corrections by op (of ``group``, or all)."""
        return Counter(c.op for c in self.corrections if group in (None, c.group))


# One frame's labels as the reviewer holds them (arrays over its M labels).
@dataclass(frozen=True)
class _Labels:
    cars: np.ndarray  # (M,) car ids (track_id)
    boxes: np.ndarray  # (M, 4)
    scores: np.ndarray  # (M,)
    machine: np.ndarray  # (M,) bool: origin "machine"
    moving: np.ndarray  # (M,) bool: the service labels it as a moving car's
    depth: np.ndarray  # (M,) z of the box's bottom centre in the camera (what hides what)
    boxes_3d: np.ndarray  # (M, 7): location (3), rotation_y, dims (3) in the frame's camera

    @classmethod
    def empty(cls) -> _Labels:
        return cls.of([])

    @classmethod
    def of(cls, labels: Sequence[Mapping[str, Any]]) -> _Labels:
        """From the service's labels of one frame (``LabelOut``)."""
        return cls(
            np.array([int(d["track_id"]) for d in labels], dtype=np.int64),
            np.array([d["bbox"] for d in labels], dtype=np.float64).reshape(-1, 4),
            np.array([1.0 if d.get("score") is None else d["score"] for d in labels], float),
            np.array([d.get("origin", "machine") == "machine" for d in labels], dtype=bool),
            np.array([(d.get("extra") or {}).get("status") == "moving" for d in labels], bool),
            np.array([d["location"][2] for d in labels], dtype=np.float64),
            np.array(
                [[*d["location"], d["rotation_y"], *d["dims"]] for d in labels], dtype=np.float64
            ).reshape(-1, 7),
        )

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))

    def without(self, keep: np.ndarray) -> _Labels:
        """The labels ``keep`` selects (a mask or indices)."""
        return _Labels(*(a[keep] for a in self._arrays()))

    def plus(self, car: int, box: np.ndarray, depth: float) -> _Labels:
        """With a placed label of ``car`` (score 1, as the service gives a person's box)."""
        row = (car, box, 1.0, False, False, depth, np.full(7, np.nan))
        return _Labels(
            *(
                np.concatenate([a, np.asarray(r, dtype=a.dtype)[None]])
                for a, r in zip(self._arrays(), row, strict=True)
            )
        )

    def shown(self) -> _Labels:
        """Without the placed labels that nearer labels cover wholly (the
        service's rule; machine labels keep theirs), nearest first as the service answers."""
        labels = self.without(np.argsort(self.depth, kind="stable"))
        placed = np.flatnonzero(~labels.machine)
        if not len(placed) or len(labels.cars) < 2:
            return labels
        # Covered only if the nearer boxes' overlaps add up to the whole box (a quick test
        # before the sampled coverage).
        b = labels.boxes
        w = np.minimum(b[placed, None, 2], b[None, :, 2]) - np.maximum(
            b[placed, None, 0], b[None, :, 0]
        )
        h = np.minimum(b[placed, None, 3], b[None, :, 3]) - np.maximum(
            b[placed, None, 1], b[None, :, 1]
        )
        inter = np.maximum(w, 0.0) * np.maximum(h, 0.0)
        nearer = labels.depth[None, :] < labels.depth[placed, None]
        area = (b[placed, 2] - b[placed, 0]) * (b[placed, 3] - b[placed, 1])
        if not ((inter * nearer).sum(axis=1) >= area - 1e-9).any():
            return labels
        coverage = occlusion_coverage(labels.boxes, labels.depth)
        full = np.flatnonzero(~labels.machine & (coverage >= 1.0))
        hidden = np.zeros(len(labels.cars), dtype=bool)
        hidden[full] = exact_coverage(labels.boxes, labels.depth, full) >= 1.0
        return labels.without(~hidden)

    def same(self, other: _Labels) -> bool:
        return (
            np.array_equal(self.cars, other.cars)
            and np.allclose(self.boxes, other.boxes, atol=1e-6)
            and np.array_equal(self.machine, other.machine)
        )


@dataclass(frozen=True)
class _Truth:
    """One frame's ground truth as :func:`mapping.evaluation.metrics.match_frame` splits it."""

    care: np.ndarray  # (C, 4) the scored cars' boxes
    care_tracks: np.ndarray  # (C,) their track ids
    ignore: np.ndarray  # (I, 4) other ground truth (not DontCare)
    dontcare: np.ndarray  # (D, 4)

    @classmethod
    def of(cls, gts: Sequence[Detection], difficulty: Difficulty) -> _Truth:
        care = [g for g in gts if g.type == "Car" and difficulty.admits(g)]
        ignore = [g for g in gts if g.type != "DontCare" and not any(g is c for c in care)]
        dontcare = [g for g in gts if g.type == "DontCare"]

        def boxes(ds: list[Detection]) -> np.ndarray:
            return np.array([d.bbox for d in ds], dtype=np.float64).reshape(-1, 4)

        tracks = np.array([-1 if g.track_id is None else g.track_id for g in care], np.int64)
        return cls(boxes(care), tracks, boxes(ignore), boxes(dontcare))

    @staticmethod
    def cars_of(gts: Sequence[Detection]) -> tuple[np.ndarray, np.ndarray]:
        """(boxes (n, 4), track ids (n,)) of every car of a frame's ground truth."""
        cars = [g for g in gts if g.type == "Car" and g.track_id is not None]
        boxes = np.array([g.bbox for g in cars], dtype=np.float64).reshape(-1, 4)
        return boxes, np.array([g.track_id for g in cars], dtype=np.int64)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of finite (N, 4) and (M, 4) boxes: :func:`mapping.geometry.boxes.iou_2d`
    without its checks (the reviewer calls it a great many times on a few boxes)."""
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.maximum(w, 0.0) * np.maximum(h, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.asarray(np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0))


def count_frame(
    boxes: np.ndarray, scores: np.ndarray, truth: _Truth, iou: float, min_height: float
) -> tuple[int, int, np.ndarray]:
    """(TP, FP, outcome) of one frame's labels, exactly as
    :func:`mapping.evaluation.metrics.match_frame` counts them (labels of type "Car").

    Args:
        boxes: (M, 4) the labels' boxes, in the order the service answered them.
        scores: (M,) their scores.
        truth: the frame's ground truth.
        iou: the IoU of a match.
        min_height: the difficulty's minimum box height (a shorter unmatched label is ignored).

    Returns:
        TP, FP and (M,) per label: the track id it matched (≥ 0), −1 a false positive, −2
        ignored.
    """
    m = len(boxes)
    outcome = np.full(m, -2, dtype=np.int64)
    if m == 0:
        return 0, 0, outcome
    iou_care = _iou(boxes, truth.care)
    hit_ignore: np.ndarray = np.asarray((_iou(boxes, truth.ignore) >= iou).any(axis=1))
    hit_dontcare = np.zeros(m, dtype=bool)
    if len(truth.dontcare):
        hit_dontcare = np.asarray(
            (intersection_over_first(boxes, truth.dontcare) >= _DONTCARE_OVERLAP).any(axis=1)
        )
    short = (boxes[:, 3] - boxes[:, 1]) < min_height
    hits = iou_care >= iou
    if (hits.sum(axis=1) <= 1).all() and (hits.sum(axis=0) <= 1).all():
        # No two labels want one car, no label two cars: the greedy match is the pairs.
        matched = hits.any(axis=1)
        if matched.any():
            outcome[matched] = truth.care_tracks[np.argmax(hits[matched], axis=1)]
        false = ~matched & ~hit_ignore & ~hit_dontcare & ~short
        outcome[false] = -1
        return int(matched.sum()), int(false.sum()), outcome
    taken = np.zeros(len(truth.care), dtype=bool)
    tp = fp = 0
    for k in np.argsort(-scores, kind="stable"):
        candidates = np.flatnonzero(~taken & (iou_care[k] >= iou))
        if candidates.size:
            c = candidates[np.argmax(iou_care[k, candidates])]
            taken[c] = True
            outcome[k] = truth.care_tracks[c]
            tp += 1
        elif hit_ignore[k] or hit_dontcare[k] or short[k]:
            continue
        else:
            outcome[k] = -1
            fp += 1
    return tp, fp, outcome


# A world box: bottom centre (3,), orientation (3, 3), (h, w, l).
_Box = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass
class _Car:
    """What the reviewer said about one car (the service's rules, as far as it needs them)."""

    id: int
    motion: str | None = None  # "parked" / "moving" as set; None: the service's own
    pin: tuple[int, _Box] | None = None
    keyframes: dict[int, _Box] = field(default_factory=dict)
    first: int = 0
    last: int = 10**9
    deleted: bool = False
    track: int | None = None  # the ground-truth car its box was set for
    landmark: int | None = None  # the machine landmark it is a part of (after a split)
    dims: np.ndarray | None = None  # (h, w, l) of the last box set (the service sizes by it)
    hidden: set[int] = field(default_factory=set)  # frames it was hidden in
    trim: tuple[int, int] | None = None  # the frames it was trimmed to (a box set extends it)

    def holds(self, frame: int) -> bool:
        if self.trim is not None and not self.trim[0] <= frame <= self.trim[1]:
            return False
        return self.first <= frame <= self.last and frame not in self.hidden

    def bounds(self, n_frames: int, boxes_at: Sequence[int] = ()) -> tuple[int, int]:
        """The frames it can be labelled in, once boxes are set in ``boxes_at``."""
        lo, hi = self.first, min(self.last, n_frames - 1)
        if self.trim is not None:
            t0, t1 = self.trim
            if len(boxes_at):
                t0, t1 = min(t0, min(boxes_at)), max(t1, max(boxes_at))
            lo, hi = max(lo, t0), min(hi, t1)
        return lo, hi

    def boxes_set(self, frames: Sequence[int]) -> None:
        """A box was set in ``frames``: a trim extends to them (as the service's)."""
        if self.trim is not None and len(frames):
            self.trim = (min(self.trim[0], min(frames)), max(self.trim[1], max(frames)))

    @property
    def placed(self) -> bool:
        return self.pin is not None or bool(self.keyframes)


@dataclass(frozen=True)
class _Step:
    op: str
    fields: dict[str, Any]


class _Changes(dict[int, _Labels]):
    """Frame → predicted labels, and where the plan places a car's box (frame → (2D box,
    depth), shown or hidden), to know which hidden boxes come back when what hid them goes."""

    def __init__(
        self, car: int = _NEW, placement: dict[int, tuple[np.ndarray, float]] | None = None
    ):
        super().__init__()
        self.car = car
        self.placement = placement or {}


@dataclass
class _Plan:
    kind: str
    steps: list[_Step]
    track: int | None
    group: str
    changes: dict[int, _Labels]
    d_tp: int
    d_fp: int
    stamp: int
    cars: frozenset[int]
    # Updates the reviewer's record of the cars once made: (ids the plan's add/split made).
    done: Callable[[int | None], None]
    placements: dict[int, dict[int, tuple[np.ndarray, float]]] = field(default_factory=dict)
    subject: tuple[str, int] = ("", 0)  # the ground-truth car ("track") or label ("car")

    @property
    def cost(self) -> int:
        return len(self.steps)


def _signature(plan: _Plan) -> tuple:
    """What identifies a plan across rounds: its kind, car, cars and corrections."""
    steps = tuple((s.op, repr(sorted(s.fields.items()))) for s in plan.steps)
    return (plan.kind, plan.track, tuple(sorted(plan.cars, key=str)), steps)


class Reviewer:
    """The simulated reviewer of one session (see the module docstring).

    Args:
        service: the review API (``all_labels``, ``correct``).
        session_id: the session whose labels it reviews (its frames already added).
        camera: camera 2 (:class:`mapping.geometry.camera.Camera`).
        T_world_cam: (F, 4, 4) the poses the session was given, by frame.
        ground_truth: frame → KITTI tracking labels.
        moving: track ids of the moving cars.
        target: the end quality.
        min_depth, max_range, nms_iou, max_truncated: the session's ``labels.min_depth``,
            ``association.max_range``, ``labels.nms_iou`` and ``labels.max_truncated`` (where
            a placed box is labelled, which machine labels give way to it).
        max_corrections: a bound on the corrections (None: 20 per ground-truth car + 50).
        error_weight: what the errors a plan fixes weigh in its gain beside the distance to
            the target it closes (see the module docstring).
        read_all: read every frame's labels back after each plan (else the frames the plan
            was expected to reach, and every frame once the target seems reached).
        lazy: evaluate a subject's plans again only when a stale one of them would be chosen
            (lazy greedy; else every stale subject every round).
        progress: called with a line now and then.
        name: the reviewer's name on its corrections.
    """

    def __init__(
        self,
        service: ReviewService,
        session_id: str,
        camera: Any,
        T_world_cam: np.ndarray,
        ground_truth: Mapping[int, Sequence[Detection]],
        moving: set[int] | frozenset[int] = frozenset(),
        target: Target | None = None,
        min_depth: float = 1.0,
        max_range: float = 100.0,
        nms_iou: float = 0.7,
        max_truncated: float = 1.0,
        max_corrections: int | None = None,
        error_weight: float = 0.1,
        read_all: bool = True,
        lazy: bool = True,
        progress: Callable[[str], None] | None = None,
        name: str = "simulated-reviewer",
    ):
        self.service, self.session_id, self.camera = service, session_id, camera
        self.T = np.asarray(T_world_cam, dtype=np.float64)
        self.n_frames = len(self.T)
        self.target = target or Target()
        self.min_depth, self.max_range, self.nms_iou = min_depth, max_range, nms_iou
        self.max_truncated = max_truncated
        self.progress = progress
        self.error_weight = error_weight
        self.read_all = read_all
        self.lazy = lazy
        self.name = name
        difficulty = self.target.difficulty
        self.truth = [_Truth.of(ground_truth.get(k, []), difficulty) for k in range(self.n_frames)]
        self.tracks = {
            t.track_id: t for t in ground_truth_tracks(ground_truth, set(moving), difficulty)
        }
        self.world = {i: t.world_boxes(self.T) for i, t in self.tracks.items()}
        self.scored = sum(len(t.care) for t in self.truth)
        n_scored_tracks = sum(1 for t in self.tracks.values() if t.scored.any())
        self.max_corrections = (
            20 * n_scored_tracks + 50 if max_corrections is None else max_corrections
        )
        self.labels: list[_Labels] = [_Labels.empty()] * self.n_frames
        self.tp = np.zeros(self.n_frames, dtype=np.int64)
        self.fp = np.zeros(self.n_frames, dtype=np.int64)
        self.outcome: list[np.ndarray] = [np.zeros(0, np.int64)] * self.n_frames
        self.car_frames: dict[int, set[int]] = {}  # car → the frames it has labels in
        self.machine_box: dict[int, _Box] = {}  # parked landmark → its fused box
        self.machine_moving: dict[int, bool] = {}  # landmark → the map's own motion test
        self.frame_cars = [_Truth.cars_of(ground_truth.get(k, [])) for k in range(self.n_frames)]
        self.cars: dict[int, _Car] = {}
        self.corrected: set[int] = set()  # the cars a correction named or made
        self.owner: dict[int, int] = {}  # a car merged into another → that one
        self.revision = 0
        self.round = 0
        self.stamp = np.zeros(self.n_frames, dtype=np.int64)  # the round a frame last changed
        self.car_stamp: dict[int, int] = {}
        self.made: list[MadeCorrection] = []
        self.made_ids: list[int] = []  # the cars the plan being made made (add, split)
        self.history: list[dict[str, Any]] = []  # per plan made: predicted and actual ΔTP, ΔFP
        self._futile: set[tuple] = set()  # plans made that changed nothing: not made again
        self._cache: dict[tuple[str, int], tuple[int, np.ndarray, list[_Plan]]] = {}
        self._reach: dict[int, np.ndarray] = {}
        # Where the reviewer's cars' boxes are placed (shown or hidden): frame → car → (box,
        # depth), and car → frames.
        self.placed_at: dict[int, dict[int, tuple[np.ndarray, float]]] = {}
        self.placed_frames: dict[int, set[int]] = {}

    # ------------------------------------------------------------------ the loop

    def run(self) -> ReviewOutcome:
        """Reviews until the target is reached, no plan gains, or the bound is hit."""
        self._read(0, self.n_frames - 1)
        start = (int(self.tp.sum()), int(self.fp.sum()), self.scored)
        stopped = "target"
        while not self._reached() or not self._confirmed():
            if len(self.made) >= self.max_corrections:
                stopped = "limit"
                break
            plan = self._best()
            if plan is None:
                stopped = "no gain"
                break
            self._make(plan)
            if self.progress is not None and (self.round % 25 == 0):
                tp, fp = int(self.tp.sum()), int(self.fp.sum())
                self.progress(
                    f"{len(self.made)} corrections: recall {tp / max(self.scored, 1):.3f} "
                    f"precision {tp / max(tp + fp, 1):.3f}"
                )
        end = (int(self.tp.sum()), int(self.fp.sum()), self.scored)
        return ReviewOutcome(
            list(self.made), start, end, self._reached(), stopped, list(self.history)
        )

    def _confirmed(self) -> bool:
        """Reads every frame back (a correction may reach frames beyond those it was
        expected to) and says whether the target still holds."""
        self._read(0, self.n_frames - 1)
        return self._reached()

    def _reached(self) -> bool:
        return self.target.reached(int(self.tp.sum()), int(self.fp.sum()), self.scored)

    def _gain(self, plan: _Plan) -> float:
        tp, fp = float(self.tp.sum()), float(self.fp.sum())
        before = self.target.distance(tp, fp, self.scored)
        after = self.target.distance(tp + plan.d_tp, fp + plan.d_fp, self.scored)
        fixed = plan.d_tp - self.target.fp_weight * plan.d_fp  # errors fixed, weighted
        return (before - after + self.error_weight * fixed) / plan.cost

    def _best(self) -> _Plan | None:
        """The plan of the largest gain. With ``lazy``, a subject (a ground-truth car, a
        labelled car) whose plans read frames that have changed since is evaluated again only
        when one of its stale plans would be chosen, or when no plan gains: a stale gain
        stands in for the fresh one until then (lazy greedy)."""
        if not self.lazy:
            plans = [(p, False) for p in self._plans()]
        else:
            plans = self._plans(stale_ok=True)
        while True:
            best: tuple[_Plan, bool] | None = None
            best_gain = 1e-9
            for plan, stale in plans:
                if _signature(plan) in self._futile:
                    continue
                gain = self._gain(plan)
                if gain > best_gain:
                    best, best_gain = (plan, stale), gain
            if best is None:
                # Only fresh plans may end the review: a stale subject may have new plans
                # (a change elsewhere can make one), which its stale ones do not show.
                stale_keys = {p.subject for p, st in plans if st}
                if not stale_keys:
                    return None
                plans = [(p, s) for p, s in plans if p.subject not in stale_keys]
                plans += [(p, False) for key in stale_keys for p in self._evaluate(key)]
                continue
            plan, stale = best
            if not stale:
                return plan
            key = plan.subject
            fresh = self._evaluate(key)
            plans = [(p, s) for p, s in plans if p.subject != key] + [(p, False) for p in fresh]

    # ------------------------------------------------------------------ reading labels

    def _read(self, first: int, last: int) -> None:
        """Reads the labels of frames ``first..last`` back from the service."""
        answer = self.service.all_labels(self.session_id, first=first, last=last)
        self.revision = int(answer["version"])
        target = self.target
        for frame in answer["frames"]:
            k = int(frame["index"])
            if not 0 <= k < self.n_frames:
                continue
            labels = _Labels.of(frame["labels"])
            if self.labels[k].same(labels) and self.round:
                continue
            for car in self.labels[k].cars.tolist():
                self.car_frames.get(car, set()).discard(k)
            for car in labels.cars.tolist():
                self.car_frames.setdefault(car, set()).add(k)
            self.labels[k] = labels
            for i in np.flatnonzero(labels.machine):
                car = int(labels.cars[i])
                self.machine_moving.setdefault(car, bool(labels.moving[i]))
                if not labels.moving[i] and car not in self.machine_box:
                    # a parked landmark's labels: its fused box
                    self.machine_box[car] = self._to_world(k, labels.boxes_3d[i])
            tp, fp, outcome = count_frame(
                labels.boxes, labels.scores, self.truth[k], target.iou, target.difficulty.min_height
            )
            self.tp[k], self.fp[k], self.outcome[k] = tp, fp, outcome
            self.stamp[k] = self.round

    def _to_world(self, frame: int, box_3d: np.ndarray) -> _Box:
        """A camera box (location, rotation_y, dims) of ``frame`` in the world."""
        T = self.T[frame]
        return (
            T[:3, :3] @ box_3d[:3] + T[:3, 3],
            T[:3, :3] @ rot_y(float(box_3d[3])),
            np.asarray(box_3d[4:7], dtype=np.float64),
        )

    def _frames_of(self, car: int) -> np.ndarray:
        """The frames in which ``car`` has a label."""
        return np.array(sorted(self.car_frames.get(car, ())), dtype=np.int64)

    # ------------------------------------------------------------------ making a plan

    def _make(self, plan: _Plan) -> None:
        self.round += 1
        made: int | None = None
        self.made_ids = []
        touched = set(plan.changes)
        for step in plan.steps:
            fields = dict(step.fields)
            for key in ("landmark",):
                if fields.get(key) == _NEW:
                    assert made is not None
                    fields[key] = made
            answer = self.service.correct(
                self.session_id, step.op, self.revision, self.name, **fields
            )
            self.revision = int(answer["revision"])
            if step.op in ("add", "split"):
                made = int(answer["landmark"])
                self.made_ids.append(made)
            self.made.append(
                MadeCorrection(step.op, fields, plan.track, plan.group, plan.kind, self._gain(plan))
            )
        plan.done(made)
        self.corrected |= set(plan.cars) | set(self.made_ids)
        for car, placement in plan.placements.items():
            self._place(self.made_ids[0] if car == _NEW else car, placement)
        for car in plan.cars | ({made} if made is not None else set()):
            self.car_stamp[car] = self.round
            touched |= set(self._frames_of(car).tolist())
        tp, fp = int(self.tp.sum()), int(self.fp.sum())
        if self.read_all:
            self._read(0, self.n_frames - 1)
        elif touched:
            self._read(min(touched), max(touched))
        if [int(self.tp.sum()) - tp, int(self.fp.sum()) - fp] == [0, 0]:
            # The service did not do what the plan predicted (a rule the prediction does not
            # model, e.g. a placed car truncated beyond labels.max_truncated): not again.
            self._futile.add(_signature(plan))
        self.history.append(
            {
                "plan": plan.kind,
                "track": plan.track,
                "cars": sorted(plan.cars),
                "made": made,
                "corrections": plan.cost,
                "predicted": [plan.d_tp, plan.d_fp],
                "actual": [int(self.tp.sum()) - tp, int(self.fp.sum()) - fp],
            }
        )

    # ------------------------------------------------------------------ plans

    def _subjects(self) -> list[tuple[str, int]]:
        subjects: list[tuple[str, int]] = [("track", t) for t in self.tracks]
        cars = {int(c) for lab in self.labels for c in lab.cars}
        return subjects + [("car", c) for c in sorted(cars)]

    @overload
    def _plans(self) -> list[_Plan]: ...
    @overload
    def _plans(self, stale_ok: Literal[True]) -> list[tuple[_Plan, bool]]: ...
    def _plans(self, stale_ok: bool = False) -> list[_Plan] | list[tuple[_Plan, bool]]:
        """Every plan, from the cache where nothing it read has changed since (with
        ``stale_ok``: from the cache also where it has, as (plan, stale))."""
        out: list[tuple[_Plan, bool]] = []
        for key in self._subjects():
            cached = self._cache.get(key)
            if cached is not None:
                fresh = self._fresh(*cached[:2], cached[2])
                if fresh or stale_ok:
                    out += [(p, not fresh) for p in cached[2]]
                    continue
            out += [(p, False) for p in self._evaluate(key)]
        return out if stale_ok else [p for p, _ in out]

    def _evaluate(self, key: tuple[str, int]) -> list[_Plan]:
        """The plans of one subject, evaluated now (and cached)."""
        plans, frames = (
            self._track_plans(self.tracks[key[1]]) if key[0] == "track" else self._car_plans(key[1])
        )
        for p in plans:
            p.subject = key
        self._cache[key] = (self.round, frames, plans)
        return plans

    def _fresh(self, stamp: int, frames: np.ndarray, plans: list[_Plan]) -> bool:
        if len(frames) and int(self.stamp[frames].max()) > stamp:
            return False
        return all(self.car_stamp.get(c, -1) <= stamp for p in plans for c in p.cars)

    def _plan(
        self,
        kind: str,
        steps: list[_Step],
        track: GroundTruthTrack | None,
        group: str,
        changes: dict[int, _Labels],
        cars: set[int],
        done: Callable[[int | None], None],
    ) -> _Plan:
        d_tp = d_fp = 0
        target = self.target
        exclude = cars | {_NEW}
        for k in list(changes):
            changes[k] = labels = self._unhide(k, changes[k], exclude)
            tp, fp, _ = count_frame(
                labels.boxes, labels.scores, self.truth[k], target.iou, target.difficulty.min_height
            )
            d_tp += tp - int(self.tp[k])
            d_fp += fp - int(self.fp[k])
        return _Plan(
            kind,
            steps,
            None if track is None else track.track_id,
            group,
            changes,
            d_tp,
            d_fp,
            self.round,
            frozenset(cars),
            done,
            {changes.car: changes.placement} if isinstance(changes, _Changes) else {},
        )

    def _unhide(self, frame: int, labels: _Labels, exclude: set[int]) -> _Labels:
        """``labels`` with the placed boxes of the reviewer's cars that are hidden now put
        back, and then hidden again where still covered (a plan may remove what hid them)."""
        added = False
        for car, (box, depth) in self.placed_at.get(frame, {}).items():
            if car in exclude or (labels.cars == car).any():
                continue
            c = self._car(car)
            if c.deleted or not c.holds(frame):
                continue
            labels, added = labels.plus(car, box, depth), True
        return labels.shown() if added else labels

    def _place(self, car: int, placement: dict[int, tuple[np.ndarray, float]]) -> None:
        """Records where ``car``'s box is placed now (replacing where it was)."""
        for k in self.placed_frames.pop(car, ()):
            self.placed_at.get(k, {}).pop(car, None)
        self.placed_frames[car] = set(placement)
        for k, got in placement.items():
            self.placed_at.setdefault(k, {})[car] = got

    # -- per ground-truth car

    def _track_plans(self, track: GroundTruthTrack) -> tuple[list[_Plan], np.ndarray]:
        group = "moving" if track.moving else "static"
        serving = Counter(
            {c: n for c, n in self._serving(track).items() if self._eligible(c, track)}
        )
        plans: list[_Plan] = []
        read = [track.frames]
        car = serving.most_common(1)[0][0] if serving else None
        if car is None:
            plans += self._add_plans(track, group)
        else:
            plans += self._pin_plans(track, group, car)
            # A parked car not placed yet: keyframes over its whole track only.
            whole = not track.moving and not self._car(car).placed
            plans += self._keyframe_plans(track, group, car, whole_only=whole)
            plans += self._merge_plans(track, group, car, serving)
            plans += self._split_plans(track, group, car)
            read.append(self._frames_of(car))
        for p in plans:
            read.append(np.fromiter(p.changes, dtype=np.int64, count=len(p.changes)))
        return plans, np.unique(np.concatenate(read)).astype(np.int64)

    def _eligible(self, car: int, track: GroundTruthTrack) -> bool:
        """Whether ``car`` may be corrected for ``track``: not deleted, and not a car the
        reviewer placed for another ground-truth car."""
        c = self._car(car)
        return not c.deleted and (not c.placed or c.track in (None, track.track_id))

    def _serving(self, track: GroundTruthTrack) -> Counter[int]:
        """Label ids by the frames in which each is the label nearest ``track`` (IoU ≥ 0.5)."""
        votes: Counter[int] = Counter()
        for i, k in enumerate(track.frames.tolist()):
            labels = self.labels[k]
            if not len(labels.cars):
                continue
            iou = _iou(labels.boxes, track.boxes[i : i + 1])[:, 0]
            j = int(np.argmax(iou))
            if iou[j] >= _SERVES_IOU:
                votes[self.owner.get(int(labels.cars[j]), int(labels.cars[j]))] += 1
        return votes

    def _car(self, car: int) -> _Car:
        car = self.owner.get(car, car)
        if car not in self.cars:
            self.cars[car] = _Car(car)
        return self.cars[car]

    def _moving(self, car: int) -> bool:
        """Whether the service takes ``car`` for a moving one (what set_box then does)."""
        c = self._car(car)
        if c.motion is not None:
            return c.motion == "moving"
        return any(
            bool(self.labels[k].moving[self.labels[k].cars == car].any())
            for k in self.car_frames.get(car, ())
        )

    def _box_fields(self, track: GroundTruthTrack, row: int) -> dict[str, Any]:
        return {
            "dims": [float(x) for x in track.dims[row]],
            "location": [float(x) for x in track.location_cam[row]],
            "rotation_y": float(track.rotation_y[row]),
        }

    def _world_box(self, track: GroundTruthTrack, row: int) -> _Box:
        loc, R = self.world[track.track_id]
        return loc[row], R[row], track.dims[row]

    def _rows(self, track: GroundTruthTrack) -> np.ndarray:
        """The rows a box may be taken from: its scored frames (all, if none is scored) whose
        own box fits them (reachable), in front of the camera."""
        rows = np.flatnonzero(track.scored) if track.scored.any() else np.arange(len(track.frames))
        ok = (track.location_cam[rows, 2] > 0.1) & self._reachable(track)[rows]
        return rows[ok]

    def _placed(
        self,
        car: int,
        frames: np.ndarray,
        boxes: np.ndarray,
        depth: np.ndarray,
        visible: np.ndarray,
    ) -> _Changes:
        """The frames' labels with ``car``'s box placed where visible (machine labels that
        duplicate it give way; placed labels covered wholly by nearer ones are hidden)."""
        if car != _NEW and self._car(car).hidden:
            visible = visible & ~np.isin(frames, list(self._car(car).hidden))
        placement = {int(frames[i]): (boxes[i], float(depth[i])) for i in np.flatnonzero(visible)}
        changes = _Changes(car, placement)
        where = dict(zip(frames.tolist(), range(len(frames)), strict=True))
        own = set(self._frames_of(car).tolist()) if car != _NEW else set()
        for k in sorted(set(where) | own):
            labels = self.labels[k]
            i = where.get(k)
            if i is not None and visible[i]:
                box = boxes[i]
                keep = labels.cars != car
                if len(labels.cars):
                    dup = _iou(labels.boxes, box[None])[:, 0] >= self.nms_iou
                    keep &= ~(dup & labels.machine)
                changes[k] = labels.without(keep).plus(car, box, float(depth[i]))
                changes[k] = changes[k].shown()
        return changes

    def _seen(
        self, frames: np.ndarray, loc: np.ndarray, R: np.ndarray, dims: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(boxes, depth, visible) of world boxes, one per frame, as the service places them."""
        T = self.T[frames]
        boxes, visible = project_world_boxes(
            self.camera, T, loc, R, dims, self.min_depth, self.max_range, self.max_truncated
        )
        depth = np.einsum("ni,ni->n", T[:, :3, 2], loc - T[:, :3, 3])  # camera z
        return boxes, depth, visible

    def _pin_changes(
        self, car: int, box: _Box, first: int = 0, last: int | None = None, at: int | None = None
    ) -> _Changes:
        """``car``'s labels pinned to ``box`` (set in frame ``at``), within frames
        ``first..last``."""
        c = self._car(car) if car != _NEW else _Car(_NEW)
        lo, hi = c.bounds(self.n_frames, () if at is None else (at,))
        lo, hi = max(first, lo), min(self.n_frames - 1 if last is None else last, hi)
        frames = np.arange(lo, hi + 1)
        loc, R, dims = box
        n = len(frames)
        seen = self._seen(
            frames, np.tile(loc, (n, 1)), np.tile(R, (n, 1, 1)), np.tile(dims, (n, 1))
        )
        return self._placed(car, frames, *seen)

    def _best_pins(self, track: GroundTruthTrack, most: int = 3) -> list[int]:
        """The rows whose box, pinned, fits the most of the track's scored frames."""
        rows = self._rows(track)
        if not len(rows):
            return []
        if len(rows) > 16:
            rows = rows[np.unique(np.linspace(0, len(rows) - 1, 16).round().astype(int))]
        scored = np.flatnonzero(track.scored)
        if not len(scored):
            return [int(rows[0])]
        frames = track.frames[scored]
        T = self.T[frames]
        fits = []
        for r in rows:
            loc, R, dims = self._world_box(track, int(r))
            n = len(frames)
            boxes, _ = project_world_boxes(
                self.camera, T, np.tile(loc, (n, 1)), np.tile(R, (n, 1, 1)), np.tile(dims, (n, 1))
            )
            fits.append(int(np.sum(paired_iou(boxes, track.boxes[scored]) >= self.target.iou)))
        order = np.argsort(-np.array(fits), kind="stable")[:most]
        return [int(rows[i]) for i in order]

    def _pin_plans(self, track: GroundTruthTrack, group: str, car: int) -> list[_Plan]:
        """Pin ``car`` to the track's box (set_motion parked first if the service takes it
        for a moving car), alone or with its labels trimmed where the pin shows a car the
        ground truth does not have there: before the first frame the pin is right in and
        after the last (one trim)."""
        c = self._car(car)
        if c.pin is not None or c.keyframes:
            return []  # a car the reviewer placed is not pinned again
        plans = []
        unpark = self._moving(car)
        for row in self._best_pins(track):
            box = self._world_box(track, row)
            frame = int(track.frames[row])
            steps = []
            if unpark:
                steps.append(_Step("set_motion", {"landmark": car, "motion": "parked"}))
            fields = {"landmark": car, "frame": frame, "box": self._box_fields(track, row)}
            steps.append(_Step("set_box", fields))
            changes = self._pin_changes(car, box, at=frame)
            right, wrong = self._right_and_wrong(changes, car, track.track_id)
            if not right:
                continue
            first, last = min(right), max(right)
            before = [k for k in wrong if k < first]
            after = [k for k in wrong if k > last]
            lo_now, hi_now = c.bounds(self.n_frames, (frame,))
            for trim in (False, True):
                if trim and not (before or after):
                    continue
                lo = first if trim and before else lo_now
                hi = last if trim and after else hi_now
                cut = _Changes(car, changes.placement)
                cut.update(changes)
                for k in self._frames_of(car).tolist() + list(changes):
                    if not lo <= k <= hi:
                        labels = cut.get(k, self.labels[k])
                        cut[k] = labels.without(labels.cars != car)
                more = [_Step("trim", {"landmark": car, "frames": [lo, hi]})] if trim else []
                cut.placement = {k: v for k, v in changes.placement.items() if lo <= k <= hi}

                def done(
                    _: int | None,
                    car: int = car,
                    frame: int = frame,
                    box: _Box = box,
                    bounds: tuple[int, int] | None = (lo, hi) if trim else None,
                ) -> None:
                    keep = self._car(car)
                    keep.motion = "parked"
                    keep.pin, keep.track, keep.dims = (frame, box), track.track_id, box[2]
                    keep.boxes_set([frame])
                    if bounds is not None:
                        keep.trim = bounds

                plans.append(self._plan("pin", steps + more, track, group, cut, {car}, done))
        return plans

    def _right_and_wrong(
        self, changes: dict[int, _Labels], car: int, track: int
    ) -> tuple[list[int], list[int]]:
        """The frames in which ``car``'s predicted label matches ``track``, and those in which
        it is a false positive."""
        right, wrong = [], []
        target = self.target
        for k, labels in changes.items():
            mine = labels.cars == car
            if not mine.any():
                continue
            _, _, outcome = count_frame(
                labels.boxes, labels.scores, self.truth[k], target.iou, target.difficulty.min_height
            )
            if (outcome[mine] == track).any():
                right.append(k)
            elif (outcome[mine] == -1).any():
                wrong.append(k)
        return sorted(right), sorted(wrong)

    def _keyframe_changes(self, car: int, keys: dict[int, _Box]) -> _Changes:
        """``car``'s labels with ``keys`` as its keyframes (as a moving car)."""
        c = self._car(car) if car != _NEW else _Car(_NEW)
        order = sorted(keys)
        lo, hi = c.bounds(self.n_frames, order)
        lo, hi = max(order[0], lo), min(order[-1], hi)
        frames = np.arange(lo, hi + 1)
        if not len(frames):
            return _Changes(car)
        loc, R, dims = interpolate_world_boxes(
            order,
            np.stack([keys[k][0] for k in order]),
            np.stack([keys[k][1] for k in order]),
            np.stack([keys[k][2] for k in order]),
            frames,
        )
        # A pinned car set moving loses its pin: its placed labels outside the span go.
        drop = car != _NEW and c.pin is not None
        changes = self._placed(car, frames, *self._seen(frames, loc, R, dims))
        if drop:
            for k in self._frames_of(car).tolist():
                if not lo <= k <= hi:
                    changes[k] = self.labels[k].without(self.labels[k].cars != car)
        return changes

    def _missed_rows(self, track: GroundTruthTrack) -> np.ndarray:
        """(N,) bool: the track's scored frames that no label matches."""
        missed = np.zeros(len(track.frames), dtype=bool)
        for i, k in enumerate(track.frames.tolist()):
            if track.scored[i]:
                missed[i] = not (self.outcome[k] == track.track_id).any()
        return missed

    def _keyframe_plans(
        self, track: GroundTruthTrack, group: str, car: int | None, whole_only: bool = False
    ) -> list[_Plan]:
        rows = self._rows(track)
        if len(rows) < 2:
            return []
        c = self._car(car) if car is not None else None
        have = dict(c.keyframes) if c is not None and c.pin is None else {}
        frames = track.frames[rows]
        first, last = int(frames[0]), int(frames[-1])
        starts: list[list[int]] = []  # frames to key before completing
        runs = [] if whole_only else self._missed_runs(track, rows, most=1)
        if not have:
            starts.append([first, last])
            starts += [[a, b] for a, b in runs]
            if runs:  # a spot fix: one keyframe at a missed frame
                starts.append([runs[0][0]])
        else:
            lo, hi = min(have), max(have)
            starts.append([])
            if first < lo:
                starts.append([first])
            if last > hi:
                starts.append([last])
            starts += [[a, b] for a, b in runs if b < lo or a > hi]
        plans, seen = [], set()
        options: list[dict[int, _Box]] = []
        for start in starts:
            keys = dict(have)
            for f in start:
                keys.setdefault(f, self._world_box(track, track.index(f)))
            # The keyframes as the completion adds them, one at a time: each a plan.
            steps_of = [keys] if len(start) == 1 and not have else self._complete(track, keys, rows)
            if len(steps_of) > 4:  # the first, the next two, and the complete keyframes
                steps_of = steps_of[:3] + steps_of[-1:]
            options += steps_of
        for keys in options:
            new = sorted(set(keys) - set(have))
            if not new or tuple(sorted(keys)) in seen:
                continue
            seen.add(tuple(sorted(keys)))
            steps: list[_Step] = []
            if car is None:
                steps.append(
                    _Step(
                        "add",
                        {
                            "frame": new[0],
                            "motion": "moving",
                            "box": self._box_fields(track, track.index(new[0])),
                        },
                    )
                )
                rest, target = new[1:], _NEW
            else:
                if not self._moving(car):
                    steps.append(_Step("set_motion", {"landmark": car, "motion": "moving"}))
                rest, target = new, car
            for f in rest:
                box = self._box_fields(track, track.index(f))
                steps.append(_Step("set_box", {"landmark": target, "frame": f, "box": box}))

            def done(
                made: int | None,
                car: int | None = car,
                keys: dict[int, _Box] = keys,
                dims: np.ndarray = keys[new[-1]][2],  # the last box set sizes the car
            ) -> None:
                c = self._car(car if car is not None else int(made or 0))
                c.motion, c.pin, c.keyframes = "moving", None, dict(keys)
                c.dims, c.track = dims, track.track_id
                c.boxes_set(list(keys))

            changes = self._keyframe_changes(car if car is not None else _NEW, keys)
            cars = set() if car is None else {car}
            plans.append(self._plan("keyframes", steps, track, group, changes, cars, done))
        return plans

    def _reachable(self, track: GroundTruthTrack) -> np.ndarray:
        """(N,) bool: the track's frames whose own 3D box, projected, fits its 2D box."""
        found = self._reach.get(track.track_id)
        if found is None:
            loc, R = self.world[track.track_id]
            boxes, visible = project_world_boxes(
                self.camera, self.T[track.frames], loc, R, track.dims
            )
            found = visible & (paired_iou(boxes, track.boxes) >= self.target.iou)
            self._reach[track.track_id] = found
        return found

    def _complete(
        self, track: GroundTruthTrack, keys: dict[int, _Box], rows: np.ndarray
    ) -> list[dict[int, _Box]]:
        """``keys``, then ``keys`` with keyframes added at the worst frame, one at a time,
        until every reachable frame of ``rows`` inside their span fits (the world baseline's
        rule): each step's keyframes."""
        keys = dict(keys)
        out = [dict(keys)]
        frames = track.frames[rows]
        reach = self._reachable(track)[rows]
        for _ in range(len(rows)):
            order = sorted(keys)
            inside = (frames > order[0]) & (frames < order[-1]) & reach & ~np.isin(frames, order)
            if not inside.any():
                break
            f = frames[inside]
            loc, R, dims = interpolate_world_boxes(
                order,
                np.stack([keys[k][0] for k in order]),
                np.stack([keys[k][1] for k in order]),
                np.stack([keys[k][2] for k in order]),
                f,
            )
            boxes, _ = project_world_boxes(self.camera, self.T[f], loc, R, dims)
            iou = paired_iou(boxes, track.boxes[rows][inside])
            if iou.min() >= self.target.iou:
                break
            worst = int(f[int(np.argmin(iou))])
            keys[worst] = self._world_box(track, track.index(worst))
            out.append(dict(keys))
        return out

    def _missed_runs(
        self, track: GroundTruthTrack, rows: np.ndarray, most: int = 2
    ) -> list[tuple[int, int]]:
        """(first, last) frames of the longest runs of missed frames among ``rows``."""
        missed = self._missed_rows(track)[rows]
        runs: list[tuple[int, int, int]] = []
        start = 0
        for i in range(len(rows) + 1):
            if i < len(rows) and missed[i]:
                continue
            if i > start:
                runs.append(
                    (i - start, int(track.frames[rows[start]]), int(track.frames[rows[i - 1]]))
                )
            start = i + 1
        runs.sort(key=lambda r: (-r[0], r[1]))
        return [(a, b) for _, a, b in runs[:most]]

    def _add_plans(self, track: GroundTruthTrack, group: str) -> list[_Plan]:
        plans = []
        for row in self._best_pins(track, most=2):
            box = self._world_box(track, row)
            frame = int(track.frames[row])
            steps = [
                _Step(
                    "add", {"frame": frame, "box": self._box_fields(track, row), "motion": "parked"}
                )
            ]

            def done(made: int | None, frame: int = frame, box: _Box = box) -> None:
                c = self._car(int(made or 0))
                c.motion, c.pin, c.track = "parked", (frame, box), track.track_id
                c.dims = box[2]

            plans.append(
                self._plan("add", steps, track, group, self._pin_changes(_NEW, box), set(), done)
            )
        plans += self._keyframe_plans(track, group, None)
        return plans

    def _merge_plans(
        self, track: GroundTruthTrack, group: str, car: int, serving: Counter[int]
    ) -> list[_Plan]:
        """Merge another label id on ``track`` into ``car``, as the service merges: where
        ``car`` has a placed box the other's labels go; where both have the machine's, the
        more confident stays; the other's labels take the size a person gave ``car``."""
        plans = []
        dims = self._car(car).dims
        for other in serving:
            if other == car or self._car(other).placed:
                continue
            changes: dict[int, _Labels] = {}
            for k in self._frames_of(other).tolist():
                labels = self.labels[k]
                mine, theirs = labels.cars == car, labels.cars == other
                if (mine & ~labels.machine).any():  # a placed box of car: the other's go
                    changes[k] = labels.without(~theirs)
                    continue
                if dims is not None:
                    labels = self._resized(k, labels, theirs, dims)
                    theirs = labels.cars == other
                if mine.any() and theirs.any():
                    both = np.flatnonzero(mine | theirs)
                    best = both[int(np.argmax(labels.scores[both]))]
                    labels = labels.without(~(mine | theirs) | (np.arange(len(mine)) == best))
                changes[k] = labels.without(np.arange(len(labels.cars)))  # a copy
            if not changes:
                continue

            def done(_: int | None, car: int = car, other: int = other) -> None:
                keep, gone = self._car(car), self._car(other)
                for k, box in gone.keyframes.items():  # as the service merges them
                    keep.keyframes.setdefault(k, box)
                keep.pin = keep.pin or gone.pin
                keep.dims = keep.dims if keep.dims is not None else gone.dims
                keep.track = keep.track if keep.track is not None else gone.track
                self.cars.pop(other, None)
                self.owner[other] = car
                for name, into in list(self.owner.items()):
                    if into == other:
                        self.owner[name] = car

            step = _Step("merge", {"landmarks": [car, other]})
            plans.append(self._plan("merge", [step], track, group, changes, {car, other}, done))
        return plans

    def _resized(self, frame: int, labels: _Labels, which: np.ndarray, dims: np.ndarray) -> _Labels:
        """``labels`` with the machine labels ``which`` selects given ``dims`` (h, w, l), as
        the service shows a corrected car's machine labels (re-projected; gone where the box
        is out of view)."""
        rows = np.flatnonzero(which & labels.machine)
        if not len(rows):
            return labels
        worlds = [self._to_world(frame, labels.boxes_3d[i]) for i in rows]
        n = len(rows)
        boxes, _, visible = self._seen(
            np.full(n, frame),
            np.stack([w[0] for w in worlds]),
            np.stack([w[1] for w in worlds]),
            np.tile(dims, (n, 1)),
        )
        new_boxes = labels.boxes.copy()
        new_boxes[rows] = np.nan_to_num(boxes)
        keep = np.ones(len(labels.cars), dtype=bool)
        keep[rows[~visible]] = False
        return replace(labels, boxes=new_boxes).without(keep)

    def _split_plans(self, track: GroundTruthTrack, group: str, car: int) -> list[_Plan]:
        """Split ``car`` where ``track`` begins, if it labels another car before that, and
        set_box the later part."""
        c = self._car(car)
        if c.keyframes or c.deleted or self._refits(car):
            return []
        frames = self._frames_of(car)
        if not len(frames):
            return []
        mine = [
            k
            for k in frames.tolist()
            if (self.outcome[k][self.labels[k].cars == car] == track.track_id).any()
        ]
        ious = {
            k: iou_2d(
                self.labels[k].boxes[self.labels[k].cars == car],
                track.boxes[track.index(k) : track.index(k) + 1],
            )
            for k in frames.tolist()
            if k in set(track.frames.tolist())
        }
        near = [k for k, v in ious.items() if v.size and v.max() >= _SERVES_IOU]
        if not near:
            return []
        cut = min(near + mine)
        before = frames[frames < cut]
        if not len(before):
            return []
        others = {
            int(x)
            for k in before.tolist()
            for x in self.outcome[k][self.labels[k].cars == car]
            if x >= 0
        }
        if not others - {track.track_id}:
            return []
        if c.pin is not None and c.pin[0] >= cut:
            return []
        plans = []
        for row in self._best_pins(track, most=1):
            box = self._world_box(track, row)
            frame = int(track.frames[row])
            if frame < cut:
                continue
            changes = self._pin_changes(_NEW, box, first=cut)
            for k in frames[frames >= cut].tolist():
                labels = changes.get(k, self.labels[k])
                changes[k] = labels.without(labels.cars != car)
            steps = [
                _Step("split", {"landmark": car, "frame": cut}),
                _Step(
                    "set_box",
                    {"landmark": _NEW, "frame": frame, "box": self._box_fields(track, row)},
                ),
            ]

            def done(
                made: int | None,
                car: int = car,
                cut: int = cut,
                frame: int = frame,
                box: _Box = box,
            ) -> None:
                self._car(car).last = cut - 1
                later = self._car(int(made or 0))
                later.first, later.pin, later.track = cut, (frame, box), track.track_id
                later.dims = box[2]
                later.landmark = self._base(car)
                later.motion = self._car(car).motion
                later.trim, later.hidden = self._car(car).trim, set(self._car(car).hidden)
                later.boxes_set([frame])

            plans.append(self._plan("split", steps, track, group, changes, {car}, done))
        return plans

    # -- per labelled car

    def _car_plans(self, car: int) -> tuple[list[_Plan], np.ndarray]:
        frames = self._frames_of(car)
        if not len(frames) or self._car(car).deleted:
            return [], frames
        group, track = self._group_of(car, frames)
        plans = []
        if any(self.fp[k] for k in frames.tolist()):
            changes = {
                k: self.labels[k].without(self.labels[k].cars != car) for k in frames.tolist()
            }
            self._suppress(changes, self._deleted_box(car))

            def done(_: int | None, car: int = car) -> None:
                self._car(car).deleted = True

            plans.append(
                self._plan(
                    "delete",
                    [_Step("delete", {"landmark": car})],
                    track,
                    group,
                    changes,
                    {car},
                    done,
                )
            )
        own = {k: self.outcome[k][self.labels[k].cars == car] for k in frames.tolist()}
        true = [k for k, o in own.items() if (o >= 0).any()]  # ascending, as frames
        false = [k for k, o in own.items() if (o == -1).all()]
        plans += self._trim_plans(car, frames, true, group, track)
        plans += self._hide_plans(car, frames, true, false, group, track)
        return plans, frames

    def _deleted_box(self, car: int, pinned: bool = True) -> _Box | None:
        """The box the service keeps machine labels off once ``car`` is deleted: a parked
        car's pin (``pinned``: if it keeps it), else its landmark's fused box (None: a moving
        car, or one a person added without a box left)."""
        if self._moving(car):
            return None
        c = self._car(car)
        if pinned and c.pin is not None:
            return c.pin[1]
        base = self._base(car)
        return self.machine_box.get(base)

    def _refits(self, car: int, frames: Sequence[int] | None = None) -> bool:
        """Whether a split changes ``car``'s labels in ``frames`` (None: any): the service
        refits the parts of a parked car (as a person set it, else as the map's motion test
        says), and a refit moves every machine label of it that no box of a person's covers."""
        c = self._car(car)
        moving = (
            self.machine_moving.get(self._base(car), False)
            if c.motion is None
            else (c.motion == "moving")
        )
        if moving or c.pin is not None:
            return False
        if frames is None:
            return True
        return any(bool(self.labels[k].machine[self.labels[k].cars == car].any()) for k in frames)

    def _base(self, car: int) -> int:
        """The machine landmark ``car`` is (a part of)."""
        landmark = self._car(car).landmark
        return car if landmark is None else landmark

    def _suppress(self, changes: dict[int, _Labels], box: _Box | None) -> None:
        """``changes`` with the machine labels that ``box`` (deleted) keeps off removed."""
        if box is None:
            return
        frames = np.arange(self.n_frames)
        n = len(frames)
        loc, R, dims = box
        boxes, _, visible = self._seen(
            frames, np.tile(loc, (n, 1)), np.tile(R, (n, 1, 1)), np.tile(dims, (n, 1))
        )
        for k in np.flatnonzero(visible).tolist():
            labels = changes.get(k, self.labels[k])
            if not labels.machine.any():
                continue
            near = _iou(labels.boxes, boxes[k : k + 1])[:, 0] >= _DELETED_IOU
            near &= labels.machine & ~labels.moving
            near &= ~np.isin(labels.cars, list(self.corrected))
            if near.any():
                changes[k] = labels.without(~near)

    def _group_of(self, car: int, frames: np.ndarray) -> tuple[str, GroundTruthTrack | None]:
        """The group and ground-truth car a car's corrections are charged to: the car its
        labels overlap most (IoU ≥ 0.1, as the relabel benchmark charges a false positive),
        else none and the static group."""
        votes: Counter[int] = Counter()
        for k in frames.tolist():
            labels = self.labels[k]
            boxes, tracks = self.frame_cars[k]
            if not len(tracks):
                continue
            iou = _iou(labels.boxes[labels.cars == car], boxes).max(axis=0)
            j = int(np.argmax(iou))
            if iou[j] >= 0.1:
                votes[int(tracks[j])] += 1
        if not votes:
            return "static", None
        track = self.tracks[votes.most_common(1)[0][0]]
        return ("moving" if track.moving else "static"), track

    def _trim_plans(
        self,
        car: int,
        frames: np.ndarray,
        true: list[int],
        group: str,
        track: GroundTruthTrack | None,
    ) -> list[_Plan]:
        """A car's false labels before its first or after its last true one (``true``: the
        frames where a label of it is true): trim it to the frames between (one correction
        for both ends)."""
        c = self._car(car)
        if not true:
            return []
        lo, hi = c.bounds(self.n_frames)
        first, last = max(int(min(true)), lo), min(int(max(true)), hi)
        outside = frames[(frames < first) | (frames > last)].tolist()
        if not any(self.fp[k] for k in outside):
            return []
        changes = {k: self.labels[k].without(self.labels[k].cars != car) for k in outside}
        step = _Step("trim", {"landmark": car, "frames": [first, last]})

        def done(_: int | None, car: int = car, span: tuple[int, int] = (first, last)) -> None:
            self._car(car).trim = span

        return [self._plan("trim", [step], track, group, changes, {car}, done)]

    def _hide_plans(
        self,
        car: int,
        frames: np.ndarray,
        true: list[int],
        false: list[int],
        group: str,
        track: GroundTruthTrack | None,
    ) -> list[_Plan]:
        """A car's false labels between true ones (a run of its labelled frames in which every
        label of it is false, ``false``, with no frame of ``true`` inside): hide it there."""
        true_at = np.array(true, dtype=np.int64)
        runs: list[list[int]] = []
        for k in false:
            # The run goes on while no true frame lies between its last frame and this one.
            between = runs and np.searchsorted(true_at, runs[-1][-1]) == np.searchsorted(true_at, k)
            if between:
                runs[-1].append(k)
            else:
                runs.append([k])
        plans = []
        for run in runs:
            lo, hi = run[0], run[-1]
            inside = frames[(frames >= lo) & (frames <= hi)].tolist()
            changes = {k: self.labels[k].without(self.labels[k].cars != car) for k in inside}
            step = _Step("hide", {"landmark": car, "frames": [lo, hi]})

            def done(_: int | None, car: int = car, lo: int = lo, hi: int = hi) -> None:
                self._car(car).hidden |= set(range(lo, hi + 1))

            plans.append(self._plan("hide", [step], track, group, changes, {car}, done))
        return plans
