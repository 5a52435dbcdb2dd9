"""The relabel benchmark on real KITTI tracking ground truth and camera trajectories.

For each sequence: the simulated single-frame detector (:mod:`mapping.benchmark.simulate`) runs on the
ground truth of every frame; its detections are (a) kept as single-frame self-annotation at a
high and at a low score threshold and (b) fed through the :class:`~mapping.landmark_map.LandmarkMap`,
whose reprojected labels are (c) the relabel output. All three are evaluated against the same
ground truth with :mod:`mapping.evaluation.metrics` (2D IoU ≥ 0.5) on each scored set of cars
(:mod:`mapping.evaluation.kitti_sets`: all in view, KITTI easy, moderate, hard;
:mod:`mapping.benchmark.set_scores`), overall and for static / moving cars separately: the
other group's ground truth is then an ignored class (it neither rewards nor penalises), and
each false positive is charged to exactly one group — the group of the car it overlaps most
(IoU ≥ 0.1), or the static group when it overlaps no car (see :func:`fp_group`). Group precisions are therefore TP_g / (TP_g + FP_g) with the FP_g
summing to the overall FP count. A ground-truth track is moving when its world-frame position
strays more than ``moving_spread`` metres from its median. Association purity is measured on
the detections (landmark id vs ground-truth track id of the car each simulated detection came
from) and on the labels matched to ground truth.

The map runs with :data:`BENCH_CONFIG` (MapConfig defaults, but a heading fused from one or
more views is vouched for): the simulated detector's heading errors are independent from
frame to frame, so here the fused appearance heading is what is measured. A real detector's
are per car, which is why the map's default vouches only for headings from motion.
"with heading" is the share of true-positive labels that have one; the viewpoint figures are
over those.

The detector's noise model is one of :data:`mapping.benchmark.simulate.NOISE_MODELS` (``--noise``); the
"trajectory" model also perturbs the poses the map is given (scale error and drift), while the
ground truth and the moving/static split keep the bundled poses; the "decoys" model adds
static non-cars that the detector reads as cars (:mod:`mapping.benchmark.decoys`), whose every label is
a false positive; the "bursty" model is another detector altogether
(:mod:`mapping.benchmark.bursty_detector`), for reporting how the map does on a detector its settings
were not chosen on. With ``--detections`` a real detector's detection files replace the
simulated detector. ``--split dev`` (0000–0005) is
for tuning, ``--split heldout`` (0006–0010) for the figures that are reported: the benchmark
measures how the map generalises, not how well it was fitted.

Run: ``selfsup3d bench-relabel`` (:mod:`mapping.benchmark.cli_bench_relabel`) or
``python bench/relabel_kitti_tracking.py``.
"""

from __future__ import annotations

import csv
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.benchmark.missed_cars import missed_cars, misses_markdown
from mapping.benchmark.simulate import NamedNoise, drive_detections
from mapping.contracts.detection_files import read_drive_detections
from mapping.contracts.detections import Detection
from mapping.contracts.kitti import read_poses, read_projection, read_tracking_labels
from mapping.evaluation import metrics
from mapping.evaluation.kitti_sets import SETS
from mapping.geometry.boxes import iou_2d
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import transform_points
from mapping.landmark_map import LandmarkMap
from mapping.map.config import FusionOptions, MapConfig

__all__ = [
    "BENCH_CONFIG",
    "SPLITS",
    "SequenceResult",
    "available_sequences",
    "equal_recall_lines",
    "evaluate_all",
    "methods_markdown",
    "misses_table",
    "parse_sequences",
    "run_lines",
    "run_sequence",
    "summary_markdown",
]

DEFAULT_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti_tracking"
METHODS = ("single@high", "single@low", "relabel")
FP_ATTRIBUTION_IOU = 0.1  # a false positive overlapping a car this much is charged to its group
# Tune on "dev", report on "heldout".
SPLITS = {"dev": "0000-0005", "heldout": "0006-0010", "all": "0000-0010"}

# One frame: (predictions, ground truth).
Frame = tuple[list[Detection], list[Detection]]
# evaluate_all's table: method → {"all", "static", "moving"} → Evaluation.
MethodTable = dict[str, dict[str, metrics.Evaluation]]


@dataclass
class SequenceResult:
    """One sequence: per method, per frame (predictions, ground truth); plus timings."""

    name: str
    frames: dict[str, list[Frame]]
    moving_tracks: set[int]
    observation_pairs: list[tuple]  # ((sequence, landmark id), (sequence, GT track id))
    label_pairs: list[tuple]
    map_seconds: float
    n_frames: int
    n_landmarks: int
    road: dict | None = None  # with road_heading_prior: the drive's calibration of it
    missed: Counter = field(default_factory=Counter)  # (group, reason) → missed cars
    care: Counter = field(default_factory=Counter)  # group → evaluated cars
    # Per scored set (mapping.evaluation.kitti_sets.SETS): (missed, care) as above.
    set_misses: dict[str, tuple[Counter, Counter]] = field(default_factory=dict)


def moving_tracks(
    labels: dict[int, list[Detection]], poses: np.ndarray, spread: float = 1.0
) -> set[int]:
    """Track ids of cars whose world position strays more than ``spread`` m from its median."""
    positions: dict[int, list[np.ndarray]] = {}
    for frame, dets in labels.items():
        for d in dets:
            if d.type == "Car" and d.track_id is not None and frame < len(poses):
                p = transform_points(poses[frame], np.array(d.location))
                positions.setdefault(d.track_id, []).append(p)
    moving = set()
    for track, pts in positions.items():
        pts_a = np.array(pts)
        if np.max(np.linalg.norm(pts_a - np.median(pts_a, axis=0), axis=1)) > spread:
            moving.add(track)
    return moving


def image_sizes(data: Path) -> dict[str, tuple[int, int]]:
    """Sequence name → (width, height) from ``sequences.tsv``."""
    with open(data / "sequences.tsv", encoding="utf-8") as f:
        return {
            r["sequence"]: (int(r["width"]), int(r["height"]))
            for r in csv.DictReader(f, delimiter="\t")
        }


BENCH_CONFIG = MapConfig(fusion=FusionOptions(appearance_heading_views=1))


def run_sequence(
    data: Path,
    name: str,
    seed: int,
    config: MapConfig,
    noise: NamedNoise | None,
    high: float,
    low: float,
    size: tuple[int, int] = (1242, 375),
    detections_path: Path | None = None,
) -> SequenceResult:
    """Simulates (or reads), relabels and collects per-frame predictions/ground truth of one
    sequence.

    With the noise model's ``trajectory``, the map is given the perturbed poses (seeded by
    ``seed`` and the sequence); the ground truth and the moving tracks keep the bundled ones.
    With its ``decoys``, the detector also reads world-fixed non-cars as cars
    (:mod:`mapping.benchmark.decoys`). With ``detections_path`` (the sequence's detection files: a folder of
    per-frame files or one tracking-layout file, :mod:`mapping.contracts.detection_files`) a real
    detector's detections replace the simulated ones,
    and ``noise`` is not used; each detection's ground-truth track (for association purity)
    is the car it matches in its frame (2D IoU ≥ 0.5).
    """
    camera = Camera.from_P(read_projection(data / "calib" / f"{name}.txt"), *size)
    poses_path = data / "poses" / f"{name}.txt"
    poses = read_poses(poses_path)
    gt = read_tracking_labels(data / "label_02" / f"{name}.txt")
    moving = moving_tracks(gt, poses)
    map_poses = poses
    if detections_path is not None:
        found = read_drive_detections(detections_path, poses_path, len(poses))
        detections = [_with_tracks(d, gt.get(k, [])) for k, d in enumerate(found)]
    else:
        assert noise is not None
        detections = drive_detections(camera, poses, gt, noise, seed * 1000 + int(name))
        if noise.trajectory is not None:
            rng = np.random.default_rng([seed, int(name), 1])
            map_poses = noise.trajectory.apply(poses, rng)
    start = time.perf_counter()
    m = LandmarkMap(camera, config)
    for k, T in enumerate(map_poses):
        m.add_frame(k, T, detections[k])
    fates: list[dict[int, str]] = [{} for _ in range(len(poses))]
    labels = [m.labels_for_frame(k, fates[k]) for k in range(len(poses))]
    map_seconds = time.perf_counter() - start
    frames: dict[str, list] = {key: [] for key in METHODS}
    obs_pairs, label_pairs = [], []
    assignments = [m.assignments(k) for k in range(len(poses))]
    matches = [metrics.match_frame(labels[k], gt.get(k, [])) for k in range(len(poses))]
    for k in range(len(poses)):
        gts = gt.get(k, [])
        dets = detections[k]
        frames["single@high"].append(([d for d in dets if (d.score or 0) >= high], gts))
        frames["single@low"].append(([d for d in dets if (d.score or 0) >= low], gts))
        frames["relabel"].append((labels[k], gts))
        for d, lid in zip(dets, assignments[k], strict=True):
            if lid is not None and d.extra.get("gt_track_id") is not None:
                obs_pairs.append(((name, lid), (name, d.extra["gt_track_id"])))
        label_pairs += [
            ((name, labels[k][i].track_id), (name, gts[j].track_id))
            for i, j, _ in matches[k].matches
        ]
    road = m.road_headings().summary() if config.calibration.road_heading_prior else None
    missed, care = missed_cars(detections, assignments, gt, matches, fates, moving)
    set_misses = {}
    for key, gt_set in SETS.items():
        set_matches = [
            metrics.match_frame(labels[k], gt.get(k, []), difficulty=gt_set.difficulty)
            for k in range(len(poses))
        ]
        set_misses[key] = missed_cars(detections, assignments, gt, set_matches, fates, moving)
    return SequenceResult(
        name, frames, moving, obs_pairs, label_pairs, map_seconds, len(poses), len(m), road,
        missed, care, set_misses,
    )  # fmt: skip


def _with_tracks(detections: list[Detection], gts: list[Detection]) -> list[Detection]:
    """``detections`` with the ground-truth track each matches (``extra["gt_track_id"]``)."""
    match = metrics.match_frame(detections, gts)
    track = {i: gts[j].track_id for i, j, _ in match.matches}
    return [
        d.with_(extra={**d.extra, "gt_track_id": track.get(i)}) for i, d in enumerate(detections)
    ]


def fp_group(pred: Detection, gts: Sequence[Detection], moving: set[int]) -> str:
    """The group ("static" or "moving") a false-positive label is charged to.

    A label that matches nothing is charged to the ground-truth car it overlaps most (2D IoU
    ≥ ``FP_ATTRIBUTION_IOU``, any car, counted or not): a mislocalised label of a moving car
    is a moving-car error. A label that overlaps no car (a hallucination) is charged to the
    static group, the conservative choice for the static-car target (the map would keep a
    hallucinated object as a static landmark).
    """
    cars = [g for g in gts if g.type == "Car"]
    if cars:
        iou = iou_2d(np.array([pred.bbox], dtype=np.float64), np.array([g.bbox for g in cars]))[0]
        k = int(np.argmax(iou))
        if iou[k] >= FP_ATTRIBUTION_IOU:
            return "moving" if cars[k].track_id in moving else "static"
    return "static"


def _split(
    frames: Sequence[Frame],
    moving: set[int],
    keep_moving: bool,
    difficulty: metrics.Difficulty = metrics.MODERATE,
) -> list[Frame]:
    """One group's view of the frames (with ``difficulty``: the ground truth that counts).

    Ground truth of the other group becomes an ignored class (a label matching it neither
    rewards nor penalises), and false positives charged to the other group
    (:func:`fp_group`) are dropped, so every false positive counts in exactly one group.
    """
    out = []
    want = "moving" if keep_moving else "static"
    for preds, gts in frames:
        match = metrics.match_frame(preds, gts, difficulty=difficulty)
        other_fp = {i for i in match.false_positives if fp_group(preds[i], gts, moving) != want}
        new = []
        for g in gts:
            is_moving = g.type == "Car" and g.track_id in moving
            if g.type == "Car" and is_moving != keep_moving:
                g = g.with_(type="Car-other-group")
            new.append(g)
        out.append(([p for i, p in enumerate(preds) if i not in other_fp], new))
    return out


def evaluate_all(
    results: list[SequenceResult], difficulty: metrics.Difficulty = metrics.MODERATE
) -> MethodTable:
    """method → {"all", "static", "moving"} → Evaluation over every sequence, of the ground
    truth that ``difficulty`` admits (a set's: :attr:`GroundTruthSet.difficulty
    <mapping.evaluation.kitti_sets.GroundTruthSet.difficulty>`; by default
    :data:`~mapping.evaluation.metrics.MODERATE`, on tracking labels KITTI hard)."""
    table: MethodTable = {}
    for method in METHODS:
        every = [f for r in results for f in r.frames[method]]
        groups = {"all": every}
        for group in ("static", "moving"):
            groups[group] = [
                f
                for r in results
                for f in _split(r.frames[method], r.moving_tracks, group == "moving", difficulty)
            ]
        table[method] = {g: metrics.evaluate(f, difficulty=difficulty) for g, f in groups.items()}
    return table


def equal_recall(
    results: list[SequenceResult],
    group: str,
    target: float,
    low: float,
    high: float,
    difficulty: metrics.Difficulty = metrics.MODERATE,
) -> tuple[float, metrics.Evaluation] | None:
    """Single-frame labels at the highest score threshold in [low, high] whose recall on
    ``group`` ("static" or "moving") of the cars ``difficulty`` admits still reaches
    ``target``: the precision single-frame self-annotation has at the relabel's recall. None
    when even ``low`` falls short."""
    keep_moving = group == "moving"

    def at(threshold: float) -> metrics.Evaluation:
        frames = []
        for r in results:  # track ids are per sequence: split each sequence on its own
            kept = [
                ([d for d in p if (d.score or 0.0) >= threshold], g)
                for p, g in r.frames["single@low"]
            ]
            frames += _split(kept, r.moving_tracks, keep_moving, difficulty)
        return metrics.evaluate(frames, difficulty=difficulty)

    best = at(low)
    if best.recall < target:
        return None
    lo, hi, found = low, high, low
    for _ in range(8):  # bisection on the threshold; recall falls as it rises
        mid = 0.5 * (lo + hi)
        ev = at(mid)
        if ev.recall >= target:
            lo, found, best = mid, mid, ev
        else:
            hi = mid
    return found, best


def summary_markdown(table: MethodTable, results: list[SequenceResult]) -> str:
    """:func:`methods_markdown` of ``table`` and :func:`run_lines` of ``results``."""
    return methods_markdown(table) + "\n" + run_lines(results)


def methods_markdown(table: MethodTable) -> str:
    """A row per method of :func:`evaluate_all`'s table: cars, recall and precision overall
    and per group, AP, depth and viewpoint figures."""
    lines = [
        "| method | cars | recall | precision | static R | static P | moving R | moving P | AP | "
        "δ<1.25 | AbsRel | RMSE | with heading | Acc_π/6 | MedErr (°) |",
        "|---|" + "---:|" * 14,
    ]
    for method, ev in table.items():
        a, s, mv = ev["all"], ev["static"], ev["moving"]
        with_heading = a.viewpoint["count"] / a.tp if a.tp else float("nan")
        lines.append(
            f"| {method} | {a.n_gt} | {a.recall:.3f} | {a.precision:.3f} | {s.recall:.3f} | "
            f"{s.precision:.3f} | {mv.recall:.3f} | {mv.precision:.3f} | {a.ap:.3f} | "
            f"{a.depth['delta_1.25']:.3f} | {a.depth['abs_rel']:.3f} | {a.depth['rmse']:.2f} | "
            f"{with_heading:.3f} | {a.viewpoint['acc_pi_6']:.3f} | "
            f"{a.viewpoint['med_err_deg']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def run_lines(results: list[SequenceResult]) -> str:
    """Association purity (of the detections, and of the labels matched to
    :data:`metrics.MODERATE <mapping.evaluation.metrics.MODERATE>` cars) and the map's time."""
    obs = [p for r in results for p in r.observation_pairs]
    lab = [p for r in results for p in r.label_pairs]
    frames = sum(r.n_frames for r in results)
    secs = sum(r.map_seconds for r in results)
    return (
        f"Association purity: detections {metrics.association_purity(obs):.4f} "
        f"({len(obs)} detections), labels {metrics.association_purity(lab):.4f} ({len(lab)}).\n"
        f"Map time: {secs:.2f} s for {frames} frames ({1000 * secs / max(frames, 1):.2f} ms/frame, "
        f"add_frame + labels_for_frame, no images).\n"
    )


def plot(table: MethodTable, path: Path) -> bool:
    """Per-10 m recall, AbsRel and MedErr of each method → PNG. False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ModuleNotFoundError:
        return False
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for method, ev in table.items():
        rows = ev["all"].per_interval
        names = [r["interval"] for r in rows]
        for ax, key in zip(axes, ("recall", "abs_rel", "med_err_deg"), strict=True):
            ax.plot(names, [r[key] for r in rows], marker="o", label=method)
            ax.set_title(key)
            ax.set_xlabel("ground-truth depth (m)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def equal_recall_lines(
    table: MethodTable,
    results: list[SequenceResult],
    low: float,
    high: float,
    difficulty: metrics.Difficulty = metrics.MODERATE,
) -> str:
    """Per group: single-frame labels at the threshold that matches the relabel's recall
    (``table``: :func:`evaluate_all` at the same ``difficulty``)."""
    text = ""
    for group in ("static", "moving"):
        ours = table["relabel"][group]
        if not ours.n_gt:
            text += f"{group.capitalize()} cars at the relabel's recall: none evaluated.\n"
            continue
        match = equal_recall(results, group, ours.recall, low, high, difficulty)
        if match is None:
            text += (
                f"{group.capitalize()} cars at the relabel's recall ({ours.recall:.3f}): "
                f"out of single-frame reach (score ≥ {low}: "
                f"{table['single@low'][group].recall:.3f}).\n"
            )
        else:
            t, ev = match
            text += (
                f"{group.capitalize()} cars at equal recall: single-frame at score ≥ {t:.3f} "
                f"recall {ev.recall:.3f} precision {ev.precision:.3f}; relabel recall "
                f"{ours.recall:.3f} precision {ours.precision:.3f}.\n"
            )
    return text


def misses_table(results: list[SequenceResult], key: str | None = None) -> tuple[str, dict]:
    """The relabel's missed cars by reason over every sequence (:mod:`mapping.benchmark.missed_cars`):
    (markdown, {group: {reason: count}, "evaluated": {group: count}}), of scored set ``key``
    (:data:`mapping.evaluation.kitti_sets.SETS`; None: of :data:`metrics.MODERATE
    <mapping.evaluation.metrics.MODERATE>`, as :func:`evaluate_all` by default)."""
    tallies = [(r.missed, r.care) if key is None else r.set_misses[key] for r in results]
    missed = sum((m for m, _ in tallies), Counter())
    care = sum((c for _, c in tallies), Counter())
    out: dict = {"evaluated": dict(care)}
    for (group, reason), n in missed.items():
        out.setdefault(group, {})[reason] = n
    return misses_markdown(missed, care), out


SEQUENCE_FILES = ("calib", "poses", "label_02")  # each sequence's NNNN.txt in these folders


def available_sequences(data: Path, text: str | None, default: str = "0000-0010") -> list[str]:
    """The sequences to run: those named (each must have its files), or by default those of
    ``default`` that ``data`` holds, naming the skipped ones on stderr."""
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: no such folder (--data: a kitti_tracking folder)")
    names = parse_sequences(text or default)
    missing = {
        name: [
            f"{sub}/{name}.txt"
            for sub in SEQUENCE_FILES
            if not (data / sub / f"{name}.txt").is_file()
        ]
        for name in names
    }
    lacking = [name for name in names if missing[name]]
    if text and lacking:
        name = lacking[0]
        raise ValueError(f"{data}: sequence {name} has no {', '.join(missing[name])}")
    found = [name for name in names if not missing[name]]
    if not found:
        raise ValueError(
            f"{data}: none of sequences {names[0]}–{names[-1]} has calib/, poses/ and label_02/ files"
        )
    if lacking:
        print(
            f"selfsup3d bench-relabel: skipping {len(lacking)} sequence(s) without calib/, poses/ or "
            f"label_02/ files in {data}: {', '.join(lacking)}",
            file=sys.stderr,
        )
    return found


def parse_sequences(text: str) -> list[str]:
    """Sequence names (``NNNN``) of ``text``: numbers and ranges, comma-separated
    (``0000-0010``, ``0001,0004``)."""
    names: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        bounds = part.split("-")
        if len(bounds) > 2 or not all(b.strip().isdigit() for b in bounds):
            raise ValueError(
                f"--sequences: {part!r} is not a sequence number or a range "
                "(e.g. 0000-0010 or 0001,0004)"
            )
        lo, hi = int(bounds[0]), int(bounds[-1])
        if hi < lo:
            raise ValueError(f"--sequences: empty range {part!r}")
        names += [f"{i:04d}" for i in range(lo, hi + 1)]
    if not names:
        raise ValueError(f"--sequences: no sequences in {text!r}")
    return names
