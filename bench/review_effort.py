"""What a reviewer saves, measured (issue 35 part 4): corrections through the review API against
keyframes from scratch, per ground-truth car, to the same end quality.

    python bench/review_effort.py [--data ../shared/data/kitti_tracking] [--sequences 0006-0010]
        [--noise default,calibrated,bursty] [--seed 0] [--out runs/review_effort]

For each noise model and each sequence (KITTI tracking ground truth and ORB-SLAM3 poses; the
held-out sequences 0006–0010 by default; nothing here is tuned, and nothing should be tuned on
them: tune on the dev sequences 0000–0005):

1. The simulated detector of the relabel benchmark runs on the ground truth
   (:func:`mapping.benchmark.simulate.drive_detections`, seeded as ``bench-relabel`` seeds it;
   the "trajectory" model's perturbed poses are what the session is given).
2. A real service (``selfsup3d serve`` in a subprocess, its own SQLite store, started here)
   gets a session with the benchmark's map settings
   (:data:`mapping.benchmark.relabel_benchmark.BENCH_CONFIG`) and the drive's frames with
   their precomputed detections, 64 per ``POST …/frames/batch``.
3. The simulated reviewer (:class:`mapping.benchmark.reviewer.Reviewer`, whose docstring defines
   the target, the corrections and the greedy rule) corrects the labels through
   ``POST …/corrections`` and reads them back through ``GET …/labels`` until the drive reaches
   recall ≥ 0.95 at precision ≥ 0.99 (2D IoU ≥ 0.7, every car in view: the benchmark's "all in
   view" set). The end quality is scored again, from the service's final labels, with
   :func:`mapping.evaluation.metrics.evaluate`.
4. The from-scratch baselines (:mod:`mapping.benchmark.keyframes`) on the same cars: the
   keyframes image-space and world-frame interpolation need per track to bring every scored
   frame of it to IoU ≥ 0.7, taking the cheapest tracks first until the drive's recall reaches
   0.95 (their labels are never false positives: they are emitted in the scored frames only).
   "world, parked as one box" is world-frame interpolation whose parked cars start from one
   keyframe (a box held in the world) instead of two.

Counts are per ground-truth car track with at least one scored frame, static and moving apart
(moving: its world position strays more than 1 m from its median), summed over the sequences:
"ours" is corrections per track by op, a baseline keyframes per track. A correction is charged
to the car it was for; a false car's deletion to the ground-truth car its labels overlap most,
or to the static group when they overlap none. The ratios are baseline / ours.

Writes ``results.json`` (every count, per sequence and in total) and ``report.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mapping.benchmark.keyframes import (  # noqa: E402
    GroundTruthTrack,
    KeyframePlan,
    cheapest_tracks,
    ground_truth_tracks,
    image_keyframes,
    world_keyframes,
)
from mapping.benchmark.relabel_benchmark import (  # noqa: E402
    BENCH_CONFIG,
    SPLITS,
    available_sequences,
    image_sizes,
    moving_tracks,
)
from mapping.benchmark.reviewer import OPS, Reviewer, ReviewOutcome, Target  # noqa: E402
from mapping.benchmark.simulate import NOISE_MODELS, drive_detections  # noqa: E402
from mapping.contracts.detections import Detection  # noqa: E402
from mapping.contracts.kitti import read_poses, read_projection, read_tracking_labels  # noqa: E402
from mapping.evaluation import metrics  # noqa: E402
from mapping.geometry.camera import Camera  # noqa: E402
from service.client import Client, Frame  # noqa: E402

DEFAULT_DATA = ROOT / ".." / "shared" / "data" / "kitti_tracking"
DEFAULT_NOISE = "default,calibrated,bursty"
GROUPS = ("static", "moving")
BASELINES = ("image", "world", "world_parked_one_box")
# The session's map settings: the relabel benchmark's.
SESSION_OPTIONS = {"map": {"fusion": {"appearance_heading_views": 1}}}
assert BENCH_CONFIG.fusion.appearance_heading_views == 1


@dataclass
class Drive:
    """One drive to review: its camera, the poses the map is given, ground truth, detections."""

    name: str
    camera: Camera
    poses: np.ndarray  # (F, 4, 4) given to the map
    ground_truth: dict[int, list[Detection]]
    moving: set[int]
    detections: list[list[Detection]]


def load_drive(
    data: Path, name: str, noise: str, seed: int, frames: tuple[int, int] | None = None
) -> Drive:
    """A sequence (frames ``first..last - 1`` of it, numbered from 0, or all) with the noise
    model's detections, seeded as the relabel benchmark seeds them."""
    size = image_sizes(data).get(name, (1242, 375))
    camera = Camera.from_P(read_projection(data / "calib" / f"{name}.txt"), *size)
    poses = read_poses(data / "poses" / f"{name}.txt")
    gt = read_tracking_labels(data / "label_02" / f"{name}.txt")
    if frames is not None:
        first, last = frames
        poses = poses[first:last]
        gt = {k - first: v for k, v in gt.items() if first <= k < last}
    moving = moving_tracks(gt, poses)
    model = NOISE_MODELS[noise]
    detections = drive_detections(camera, poses, gt, model, seed * 1000 + int(name))
    map_poses = poses
    if model.trajectory is not None:
        map_poses = model.trajectory.apply(poses, np.random.default_rng([seed, int(name), 1]))
    return Drive(name, camera, map_poses, gt, moving, detections)


def post_drive(client: Client, drive: Drive, batch: int = 64) -> str:
    """A new session with the drive's frames and detections; returns its id."""
    camera = {
        "P": drive.camera.P.ravel().tolist(),
        "width": drive.camera.width,
        "height": drive.camera.height,
    }
    session = client.create_session(
        camera, name=f"review-effort {drive.name}", options=SESSION_OPTIONS
    )
    frames = [
        Frame(
            k,
            T,
            float(k) * 0.1,
            detections=[_wire(d) for d in drive.detections[k] if d.location[2] > 0],
        )
        for k, T in enumerate(drive.poses)
    ]
    for _ in client.stream_frames(session["id"], frames, batch_size=batch):
        pass
    return str(session["id"])


def _wire(d: Detection) -> dict[str, Any]:
    return d.as_wire()


@dataclass
class DriveResult:
    """One drive's review and baselines."""

    name: str
    tracks: dict[str, int]  # group → scored tracks
    scored: int
    outcome: ReviewOutcome
    end_quality: dict[str, float]  # from the service's final labels
    baselines: dict[str, dict[str, Any]]
    seconds: float
    session_id: str
    ours: dict[str, Counter[str]] = field(default_factory=dict)  # group → op → count


def quality(
    frames: list[tuple[list[Detection], list[Detection]]], target: Target
) -> dict[str, float]:
    ev = metrics.evaluate(frames, iou_threshold=target.iou, difficulty=target.difficulty)
    return {
        "recall": ev.recall,
        "precision": ev.precision,
        "tp": ev.tp,
        "fp": ev.fp,
        "scored": ev.n_gt,
    }


def service_frames(
    client: Client, session_id: str, drive: Drive
) -> list[tuple[list[Detection], list[Detection]]]:
    """(labels, ground truth) of every frame, the labels as the service answers them."""
    answer = client.all_labels(session_id)
    by_frame = {
        int(f["index"]): [Detection.from_wire(d).with_(track_id=d["track_id"]) for d in f["labels"]]
        for f in answer["frames"]
    }
    return [(by_frame.get(k, []), drive.ground_truth.get(k, [])) for k in range(len(drive.poses))]


def baselines(drive: Drive, target: Target) -> dict[str, dict[str, Any]]:
    """Each from-scratch baseline on the drive: keyframes per group of the tracks taken, and
    the recall and precision their labels reach."""
    tracks = [
        t
        for t in ground_truth_tracks(drive.ground_truth, drive.moving, target.difficulty)
        if t.scored.any()
    ]
    scored = sum(int(t.scored.sum()) for t in tracks)
    kinds: dict[str, Callable[[GroundTruthTrack], KeyframePlan]] = {
        "image": lambda t: image_keyframes(t, target.iou),
        "world": lambda t: world_keyframes(t, drive.camera, drive.poses, target.iou),
        "world_parked_one_box": lambda t: world_keyframes(
            t, drive.camera, drive.poses, target.iou, start="ends" if t.moving else "one"
        ),
    }
    out: dict[str, dict[str, Any]] = {}
    for kind, plan_of in kinds.items():
        plans = [plan_of(t) for t in tracks]
        taken, reached = cheapest_tracks(plans, scored, target.recall)
        keyframes = {g: sum(plans[i].cost for i in taken if _group(tracks[i]) == g) for g in GROUPS}
        out[kind] = {
            "keyframes": keyframes,
            "tracks_taken": {g: sum(1 for i in taken if _group(tracks[i]) == g) for g in GROUPS},
            "keyframes_all_tracks": {
                g: sum(p.cost for p, t in zip(plans, tracks, strict=True) if _group(t) == g)
                for g in GROUPS
            },
            "recall": reached / scored if scored else 1.0,
            "precision": 1.0,  # labels in scored frames only, each at IoU ≥ the target's
            "unreachable": sum(p.unreachable for p in plans),
        }
    return out


def _group(track: GroundTruthTrack) -> str:
    return "moving" if track.moving else "static"


def review_drive(
    client: Client,
    drive: Drive,
    target: Target | None = None,
    log: Callable[[str], None] | None = None,
    max_corrections: int | None = None,
    keep: bool = False,
) -> DriveResult:
    """Posts the drive to the service, reviews it, and runs the baselines; deletes the
    session after (``keep``: leaves it)."""
    target = target or Target()
    start = time.perf_counter()
    session_id = post_drive(client, drive)
    config = BENCH_CONFIG
    reviewer = Reviewer(
        client,
        session_id,
        drive.camera,
        drive.poses,
        drive.ground_truth,
        drive.moving,
        target,
        min_depth=config.labels.min_depth,
        max_range=config.association.max_range,
        nms_iou=config.labels.nms_iou,
        max_truncated=config.labels.max_truncated,
        max_corrections=max_corrections,
        progress=(lambda line: log(f"  {drive.name}: {line}")) if log else None,
    )
    outcome = reviewer.run()
    end = quality(service_frames(client, session_id, drive), target)
    tracks = [
        t
        for t in ground_truth_tracks(drive.ground_truth, drive.moving, target.difficulty)
        if t.scored.any()
    ]
    result = DriveResult(
        drive.name,
        {g: sum(1 for t in tracks if _group(t) == g) for g in GROUPS},
        reviewer.scored,
        outcome,
        end,
        baselines(drive, target),
        time.perf_counter() - start,
        session_id,
    )
    result.ours = {g: outcome.by_op(g) for g in GROUPS}
    if not keep:
        client.delete_session(session_id)
    return result


# ---------------------------------------------------------------------- the report


def _ratio(a: float, b: float) -> float:
    return a / b if b else math.inf


def summary(results: list[DriveResult]) -> dict[str, Any]:
    """Totals over drives, per group and for all: tracks, corrections by op, baselines."""
    out: dict[str, Any] = {}
    for group in (*GROUPS, "all"):
        groups = GROUPS if group == "all" else (group,)
        tracks = sum(r.tracks[g] for r in results for g in groups)
        ops = Counter[str]()
        for r in results:
            for g in groups:
                ops.update(r.ours[g])
        total = sum(ops.values())
        row: dict[str, Any] = {
            "tracks": tracks,
            "corrections": {op: ops.get(op, 0) for op in OPS},
            "corrections_total": total,
            "per_track": {op: _ratio(ops.get(op, 0), tracks) for op in OPS},
            "per_track_total": _ratio(total, tracks),
        }
        for kind in BASELINES:
            keyframes = sum(r.baselines[kind]["keyframes"][g] for r in results for g in groups)
            row[kind] = {
                "keyframes": keyframes,
                "per_track": _ratio(keyframes, tracks),
                "ratio": _ratio(keyframes, total),
            }
        out[group] = row
    tp0 = sum(r.outcome.start[0] for r in results)
    fp0 = sum(r.outcome.start[1] for r in results)
    scored = sum(r.scored for r in results)
    tp, fp = sum(r.end_quality["tp"] for r in results), sum(r.end_quality["fp"] for r in results)
    out["quality"] = {
        "machine": {"recall": _ratio(tp0, scored), "precision": _ratio(tp0, tp0 + fp0)},
        "reviewed": {"recall": _ratio(tp, scored), "precision": _ratio(tp, tp + fp)},
        "drives_reaching_target": sum(1 for r in results if r.outcome.reached),
        "drives": len(results),
        "baselines": {
            kind: {
                "recall": _ratio(
                    sum(r.baselines[kind]["recall"] * r.scored for r in results), scored
                ),
                "precision": 1.0,
            }
            for kind in BASELINES
        },
    }
    return out


def markdown(noise: str, sequences: str, s: dict[str, Any]) -> str:
    q = s["quality"]
    lines = [
        f"### Noise model {noise}, sequences {sequences}",
        "",
        "| group | tracks | " + " | ".join(OPS) + " | ours total "
        "| image kf | world kf | world kf, parked one box | image/ours | world/ours "
        "| world one box/ours |",
        "|---|" + "---:|" * (len(OPS) + 8),
    ]
    for group in (*GROUPS, "all"):
        row = s[group]
        per = row["per_track"]
        lines.append(
            f"| {group} | {row['tracks']} | "
            + " | ".join(f"{per[op]:.2f}" for op in OPS)
            + f" | **{row['per_track_total']:.2f}** | {row['image']['per_track']:.2f} | "
            f"{row['world']['per_track']:.2f} | {row['world_parked_one_box']['per_track']:.2f} | "
            f"**{row['image']['ratio']:.2f}×** | **{row['world']['ratio']:.2f}×** | "
            f"{row['world_parked_one_box']['ratio']:.2f}× |"
        )
    b = q["baselines"]
    lines += [
        "",
        "Per ground-truth track (scored in ≥ 1 frame); kf = keyframes from scratch. End quality "
        f"(IoU ≥ 0.7, all in view): machine labels recall {q['machine']['recall']:.3f} "
        f"precision {q['machine']['precision']:.3f} → reviewed recall "
        f"{q['reviewed']['recall']:.3f} precision {q['reviewed']['precision']:.3f} "
        f"({q['drives_reaching_target']}/{q['drives']} drives at the target); from scratch: "
        + ", ".join(
            f"{k} recall {v['recall']:.3f} precision {v['precision']:.3f}" for k, v in b.items()
        )
        + ".",
        "",
    ]
    return "\n".join(lines)


def drive_json(r: DriveResult) -> dict[str, Any]:
    return {
        "sequence": r.name,
        "tracks": r.tracks,
        "scored": r.scored,
        "corrections": {g: dict(r.ours[g]) for g in GROUPS},
        "corrections_made": [
            {"op": c.op, "track": c.track, "group": c.group, "plan": c.plan, "gain": c.gain}
            for c in r.outcome.corrections
        ],
        "machine": {"tp": r.outcome.start[0], "fp": r.outcome.start[1]},
        "reviewer_end": {"tp": r.outcome.end[0], "fp": r.outcome.end[1]},
        "end_quality": r.end_quality,
        "plans": r.outcome.plans,
        "plans_predicted_exactly": sum(p["predicted"] == p["actual"] for p in r.outcome.plans),
        "reached": r.outcome.reached,
        "stopped": r.outcome.stopped,
        "baselines": r.baselines,
        "seconds": r.seconds,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="kitti_tracking folder")
    parser.add_argument(
        "--sequences",
        default=SPLITS["heldout"],
        help="e.g. 0006-0010 (default: the held-out split)",
    )
    parser.add_argument(
        "--noise",
        default=DEFAULT_NOISE,
        help=f"comma-separated noise models (of {', '.join(NOISE_MODELS)})",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "review_effort")
    parser.add_argument(
        "--max-corrections",
        type=int,
        default=None,
        help="per drive (default: 20 per ground-truth track + 50)",
    )
    args = parser.parse_args(argv)
    noises = [n.strip() for n in args.noise.split(",") if n.strip()]
    for n in noises:
        if n not in NOISE_MODELS:
            parser.error(
                f"--noise: unknown model {n!r} (expected one of {', '.join(NOISE_MODELS)})"
            )
    names = available_sequences(args.data, args.sequences)
    from trainer.service_process import ServiceProcess  # httpx only, no torch

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    report, results_out = [], {}
    args.out.mkdir(parents=True, exist_ok=True)
    with (
        tempfile.TemporaryDirectory() as tmp,
        ServiceProcess(Path(tmp) / "store", env={"OMP_NUM_THREADS": "1"}) as service,
    ):
        client = Client(service.url, service.api_key, timeout=600.0)
        for noise in noises:
            results = []
            for name in names:
                log(f"[{noise}] sequence {name}: posting detections, reviewing")
                r = review_drive(
                    client,
                    load_drive(args.data, name, noise, args.seed),
                    log=log,
                    max_corrections=args.max_corrections,
                )
                results.append(r)
                total = sum(sum(c.values()) for c in r.ours.values())
                log(
                    f"[{noise}] sequence {name}: {total} corrections for {sum(r.tracks.values())} "
                    f"tracks, recall {r.end_quality['recall']:.3f} precision "
                    f"{r.end_quality['precision']:.3f} ({r.outcome.stopped}), {r.seconds:.0f} s"
                )
            s = summary(results)
            report.append(markdown(noise, args.sequences, s))
            results_out[noise] = {"summary": s, "drives": [drive_json(r) for r in results]}
            (args.out / "results.json").write_text(
                json.dumps({"sequences": names, "seed": args.seed, "noise": results_out}, indent=1)
            )
        client.close()
    text = "\n".join(report)
    print(text)
    (args.out / "report.md").write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
