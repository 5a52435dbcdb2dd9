"""AB3DMOT beside ``relabel``: a real tracker as a second label source on the same detections.

    make ab3dmot-venv   # once: the peer's own environment, .venv-ab3dmot (bench/peers/)
    OMP_NUM_THREADS=1 .venv/bin/python bench/ab3dmot_peer.py --split dev --noise all \\
        --settings sweep --out runs/ab3dmot_dev
    OMP_NUM_THREADS=1 .venv/bin/python bench/ab3dmot_peer.py --split heldout --noise all \\
        --best-from runs/ab3dmot_dev/results.json --repeat 2 --out runs/ab3dmot_heldout

Per noise model, each sequence's detections come from the relabel benchmark's own simulated
detector (the seeds of :func:`mapping.benchmark.relabel_benchmark.run_sequence`, the map's poses
with the trajectory model). ``relabel`` runs as ``bench-relabel`` runs it; AB3DMOT
(``pure-ab-3d-mot``, its library unedited, its defaults the original's KITTI Car settings)
runs in a second process with the peer's environment (``bench/peers/ab3dmot_runner.py``): the
detections go to the world frame through the poses, the tracker runs frame by frame, and
what it outputs per frame (confirmed tracks, and tracks coasting on their prediction through
missed frames, fewer than ``max_age``) comes back, is projected into that frame as KITTI labels
(the 2D box: the 3D box's projection clipped to the image) and is scored by
:func:`~mapping.benchmark.relabel_benchmark.evaluate_all`, the benchmark's own evaluation, in
the slot of the relabel labels, so both are scored on the same sets. AB3DMOT runs online, as
it is built to: a frame's labels are what it outputs in that frame.

Frames per CPU-second: :func:`time.process_time` over ``add_frame`` + ``labels_for_frame``
for ``relabel`` (a pass of its own, on the same detections), and over the runner's frame loop
(world transform, tracker, output) plus the projection into labels for AB3DMOT; with
``--repeat N`` each is the least of N passes.

``--settings defaults|sweep|FILE.json`` picks the AB3DMOT settings (a JSON list of
:data:`SWEEP`-like dicts); every run marks, per noise model, the setting of highest recall at
precision ≥ ``--min-precision`` (0.95), and ``--best-from`` runs, per noise model, the setting
that a dev run's ``results.json`` chose, beside the others. ``--sequences`` replaces
``--split``. A markdown table per noise model goes to stdout (and ``report.md``), every figure
to ``results.json``; progress goes to stderr. Without the peer's environment it exits 2 with
the command that makes it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mapping.benchmark.relabel_benchmark import (
    BENCH_CONFIG,
    DEFAULT_DATA,
    SPLITS,
    SequenceResult,
    available_sequences,
    image_sizes,
    run_sequence,
)
from mapping.benchmark.set_scores import TRACK_IOUS, SetScores, score_sets
from mapping.benchmark.simulate import NOISE_MODELS, NamedNoise, drive_detections
from mapping.contracts.detections import Detection
from mapping.contracts.kitti import read_poses, read_projection, read_tracking_labels
from mapping.evaluation.kitti_sets import HEADLINE, SETS, GroundTruthSet
from mapping.geometry.boxes import float3, float4
from mapping.geometry.camera import Camera
from mapping.geometry.reprojection import project_landmarks
from mapping.geometry.transforms import alpha_from_rotation_y, rot_y
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from selfsup3d.command import ArgumentParser, CommandError, command

ROOT = Path(__file__).resolve().parents[1]
PEER_VENV = ROOT / ".venv-ab3dmot"
RUNNER = ROOT / "bench" / "peers" / "ab3dmot_runner.py"
MAKE_VENV = "make ab3dmot-venv"

DEFAULTS = {"name": "defaults"}  # the library's own: the original AB3DMOT's KITTI Car settings


def _setting(name: str, **fields) -> dict:
    return {"name": name, **fields}


# The sweep (chosen on the dev sequences): the detections' score (s: min_score; all of them by
# default), the gate (3D GIoU ≥ -0.2 by default; giou-0.5; dist4m: box centres within 4 m), how
# long a track coasts (age: max_age, 2 by default: one missed frame) and how many hits confirm
# it (hits: min_hits, 3 by default). A distance metric's threshold is a negative affinity.
SWEEP: list[dict] = [
    DEFAULTS,
    _setting("giou-0.5", threshold=-0.5),
    _setting("s0.3 giou-0.5", min_score=0.3, threshold=-0.5),
    _setting("s0.3 giou-0.5 age3", min_score=0.3, threshold=-0.5, max_age=3),
    _setting("s0.5 giou-0.5 age3", min_score=0.5, threshold=-0.5, max_age=3),
    _setting("s0.5 giou-0.5 age3 hits5", min_score=0.5, threshold=-0.5, max_age=3, min_hits=5),
    _setting("s0.5 dist4m age3", min_score=0.5, metric="dist_3d", threshold=-4.0, max_age=3),
    _setting("s0.7", min_score=0.7),
    _setting("s0.7 giou-0.5 age3", min_score=0.7, threshold=-0.5, max_age=3),
    _setting("s0.7 giou-0.5 age3 hits5", min_score=0.7, threshold=-0.5, max_age=3, min_hits=5),
]


@dataclass
class PeerSequence:
    """One sequence: what both label sources see, relabel's scored result and CPU time."""

    name: str
    camera: Camera
    T_world_cam: np.ndarray  # (N, 4, 4) the poses the map (and AB3DMOT) are given
    detections: list[list[Detection]]
    result: SequenceResult  # run_sequence's: the ground truth and relabel's labels, scored
    relabel_cpu: float  # process time of add_frame + labels_for_frame over the drive


def detection_rows(detections: list[list[Detection]]) -> np.ndarray:
    """(M, 9) rows ``frame, h, w, l, x, y, z, rotation_y, score`` (the runner's input)."""
    rows = [
        (k, *d.dims, *d.location, d.rotation_y, d.score if d.score is not None else 1.0)
        for k, dets in enumerate(detections)
        for d in dets
    ]
    return np.array(rows, dtype=np.float64).reshape(-1, 9)


def tracks_to_labels(
    camera: Camera, T_world_cam: np.ndarray, tracks: np.ndarray
) -> list[list[Detection]]:
    """The runner's world-frame output as KITTI labels of every frame.

    Args:
        camera: camera 2.
        T_world_cam: (N, 4, 4) the poses of the N frames.
        tracks: (K, 11) rows ``frame, track_id, h, w, l, x, y, z, yaw, score, observed``
            (world frame, ``yaw`` about the world y axis).

    Returns:
        N lists of Detections (type Car): each box seen from its frame, its 2D box the
        projection of the 3D box clipped to the image; boxes out of view are left out.
        ``extra["coasting"]`` marks a box of a frame its track was not observed in.
    """
    tracks = np.asarray(tracks, dtype=np.float64).reshape(-1, 11)
    out: list[list[Detection]] = [[] for _ in range(len(T_world_cam))]
    order = np.argsort(tracks[:, 0], kind="stable")
    tracks = tracks[order]
    frames = tracks[:, 0].astype(int)
    bounds = np.searchsorted(frames, np.arange(len(T_world_cam) + 1))
    for k in np.flatnonzero(np.diff(bounds)):
        rows = tracks[bounds[k] : bounds[k + 1]]
        dims = rows[:, 2:5]
        proj = project_landmarks(camera, T_world_cam[k], rows[:, 5:8], rot_y(rows[:, 8]), dims)
        for i in np.flatnonzero(proj.visible):
            x = proj.location_cam[i]
            ry = float(proj.rotation_y[i])
            out[k].append(
                Detection(
                    alpha=float(alpha_from_rotation_y(ry, x[0], x[2])),
                    bbox=float4(proj.boxes[i]),
                    dims=float3(dims[i]),
                    location=float3(x),
                    rotation_y=ry,
                    score=float(rows[i, 9]),
                    track_id=int(rows[i, 1]),
                    extra={"coasting": bool(rows[i, 10] < k)},
                )
            )
    return out


def prepare(
    data: Path,
    name: str,
    noise: NamedNoise,
    seed: int,
    size: tuple[int, int],
    config: MapConfig,
    repeat: int = 1,
) -> PeerSequence:
    """One sequence's detections (the benchmark's), relabel's scored result and CPU time (the
    least of ``repeat`` passes)."""
    camera = Camera.from_P(read_projection(data / "calib" / f"{name}.txt"), *size)
    poses = read_poses(data / "poses" / f"{name}.txt")
    gt = read_tracking_labels(data / "label_02" / f"{name}.txt")
    detections = drive_detections(camera, poses, gt, noise, seed * 1000 + int(name))
    if noise.trajectory is not None:  # the map's poses; the camera saw with the true ones
        poses = noise.trajectory.apply(poses, np.random.default_rng([seed, int(name), 1]))
    result = run_sequence(data, name, seed, config, noise, 0.7, 0.3, size)
    cpu = np.inf
    for _ in range(repeat):
        start = time.process_time()
        m = LandmarkMap(camera, config)
        for k, T in enumerate(poses):
            m.add_frame(k, T, detections[k])
        labels = [m.labels_for_frame(k) for k in range(len(poses))]
        cpu = min(cpu, time.process_time() - start)
        if sum(map(len, labels)) != sum(len(p) for p, _ in result.frames["relabel"]):
            raise AssertionError(f"sequence {name}: the timed relabel pass labelled other cars")
    return PeerSequence(name, camera, poses, detections, result, float(cpu))


def peer_python(venv: Path) -> Path:
    """The peer environment's python; a CommandError naming how to create it if missing."""
    python = venv / "bin" / "python"
    if not python.is_file():
        raise CommandError(f"no AB3DMOT environment at {venv} (create it with: {MAKE_VENV})")
    return python


def run_peer(
    python: Path, settings: list[dict], sequences: list[PeerSequence], repeat: int = 1
) -> list[dict[str, tuple[np.ndarray, float]]]:
    """Per setting: sequence → (the runner's tracks (K, 11), its CPU seconds: the least of
    ``repeat`` passes)."""
    with tempfile.TemporaryDirectory(prefix="ab3dmot-") as tmp:
        in_dir, out_dir = Path(tmp) / "in", Path(tmp) / "out"
        in_dir.mkdir()
        (in_dir / "settings.json").write_text(json.dumps(settings), encoding="utf-8")
        for s in sequences:
            np.savez(
                in_dir / f"{s.name}.npz",
                T_world_cam=s.T_world_cam,
                detections=detection_rows(s.detections),
            )
        command = [str(python), str(RUNNER), str(in_dir), str(out_dir), str(repeat)]
        subprocess.run(command, check=True)
        found = []
        for i in range(len(settings)):
            per_sequence = {}
            for s in sequences:
                with np.load(out_dir / str(i) / f"{s.name}.npz") as f:
                    per_sequence[s.name] = (f["tracks"], float(f["cpu_seconds"]))
            found.append(per_sequence)
    return found


def score(
    sequences: list[PeerSequence],
    labels: dict[str, list[list[Detection]]],
    sets: dict[str, GroundTruthSet] = SETS,
) -> dict[str, SetScores]:
    """Set key → the benchmark's own figures (:func:`~mapping.benchmark.set_scores.score_sets`)
    of ``labels`` (sequence → per-frame labels), put in the relabel slot of each sequence's
    result: read them as ``table["relabel"]`` and ``tracks["relabel"]``."""
    results = []
    for s in sequences:
        gts = [g for _, g in s.result.frames["relabel"]]
        # The other methods' slots get no labels: their figures are not read here.
        frames = {m: [([], g) for g in gts] for m in s.result.frames}
        frames["relabel"] = [(labels[s.name][k], g) for k, g in enumerate(gts)]
        results.append(replace(s.result, frames=frames))
    return score_sets(results, sets)


def row(source: str, scores: dict[str, SetScores], frames: int, cpu: float) -> dict:
    """One label source's figures on the first (headline) set of ``scores``, the report's row,
    and every set's evaluations and track shares for results.json."""
    headline = next(iter(scores.values()))
    table = headline.table["relabel"]
    a = table["all"]
    return {
        "source": source,
        "recall": a.recall,
        "static_recall": table["static"].recall,
        "moving_recall": table["moving"].recall,
        "precision": a.precision,
        "abs_rel": a.depth["abs_rel"],
        "med_err_deg": a.viewpoint["med_err_deg"],
        "with_heading": a.viewpoint["count"] / a.tp if a.tp else float("nan"),
        "tracks": headline.tracks["relabel"][TRACK_IOUS[0]]["all"].share,
        "cpu_seconds": cpu,
        "frames_per_cpu_second": frames / cpu if cpu > 0 else float("inf"),
        "sets": {
            key: {
                "evaluations": {g: e.as_dict() for g, e in sc.table["relabel"].items()},
                "tracks": {
                    str(iou): {g: c.as_dict() for g, c in by_group.items()}
                    for iou, by_group in sc.tracks["relabel"].items()
                },
            }
            for key, sc in scores.items()
        },
    }


def best_setting(rows: list[dict], min_precision: float) -> dict | None:
    """The row of highest recall among those with precision ≥ ``min_precision``."""
    ok = [r for r in rows if r["precision"] >= min_precision]
    return max(ok, key=lambda r: r["recall"]) if ok else None


def markdown(rows: list[dict], sets: dict[str, GroundTruthSet]) -> str:
    """The headline set's table, then recall / precision on every scored set."""
    lines = [
        "| label source | recall | static | moving | precision | AbsRel | MedErr (°) | "
        f"with heading | tracks @{TRACK_IOUS[0]} | frames per CPU-second |",
        "|---|" + "---:|" * 9,
    ]
    for r in rows:
        lines.append(
            f"| {r['source']} | {r['recall']:.3f} | {r['static_recall']:.3f} | "
            f"{r['moving_recall']:.3f} | {r['precision']:.3f} | {r['abs_rel']:.3f} | "
            f"{r['med_err_deg']:.2f} | {r['with_heading']:.3f} | {r['tracks']:.3f} | "
            f"{r['frames_per_cpu_second']:,.0f} |"
        )
    lines += [
        "",
        "Recall / precision per scored set:",
        "",
        "| label source | " + " | ".join(s.title for s in sets.values()) + " |",
        "|---|" + "---:|" * len(sets),
    ]
    for r in rows:
        cells = [r["sets"][key]["evaluations"]["all"] for key in sets]
        text = " | ".join(f"{e['recall']:.3f} / {e['precision']:.3f}" for e in cells)
        lines.append(f"| {r['source']} | {text} |")
    return "\n".join(lines) + "\n"


def run_noise(
    data: Path,
    names: list[str],
    noise_name: str,
    settings: list[dict],
    python: Path,
    seed: int,
    min_precision: float,
    config: MapConfig = BENCH_CONFIG,
    repeat: int = 1,
    headline: str = HEADLINE,
) -> dict:
    """relabel and every AB3DMOT setting on one noise model: {"rows", "best", "markdown"}, the
    rows' figures and the best setting on the ``headline`` set (every set in the JSON)."""
    noise = NOISE_MODELS[noise_name]
    sets = {headline: SETS[headline]} | SETS  # the headline first
    sizes = image_sizes(data)
    sequences = []
    for name in names:
        size = sizes.get(name, (1242, 375))
        sequences.append(prepare(data, name, noise, seed, size, config, repeat))
        s = sequences[-1]
        print(
            f"{noise_name} {name}: {len(s.T_world_cam)} frames, relabel {s.relabel_cpu:.2f} CPU s",
            file=sys.stderr,
        )
    n_frames = sum(len(s.T_world_cam) for s in sequences)
    relabel = {s.name: [p for p, _ in s.result.frames["relabel"]] for s in sequences}
    rows = [
        row(
            "relabel",
            score(sequences, relabel, sets),
            n_frames,
            sum(s.relabel_cpu for s in sequences),
        )
    ]
    for setting, found in zip(settings, run_peer(python, settings, sequences, repeat), strict=True):
        start = time.process_time()
        labels = {
            s.name: tracks_to_labels(s.camera, s.T_world_cam, found[s.name][0]) for s in sequences
        }
        projection = time.process_time() - start
        tracker = sum(c for _, c in found.values())
        name = f"AB3DMOT {setting.get('name', '?')}"
        r = row(name, score(sequences, labels, sets), n_frames, tracker + projection)
        r.update(setting=setting, tracker_cpu_seconds=tracker, projection_cpu_seconds=projection)
        rows.append(r)
    best = best_setting(rows[1:], min_precision)
    text = f"Noise model {noise_name} ({noise.help}); sequences {','.join(names)}; "
    text += f"{n_frames} frames; {sets[headline].title} ({sets[headline].describe()}).\n\n"
    text += markdown(rows, sets)
    shown = [rows[1]] + [r for r in rows[2:] if r is best or r["source"].endswith("(best on dev)")]
    speed = "; ".join(
        f"{r['source']} {rows[0]['frames_per_cpu_second'] / r['frames_per_cpu_second']:.2f}x"
        for r in shown
    )
    text += f"\nrelabel's frames per CPU-second over AB3DMOT's: {speed}.\n"
    if best is None:
        text += f"No AB3DMOT setting reaches precision {min_precision}.\n"
    else:
        text += f"Best AB3DMOT setting here at precision ≥ {min_precision}: {best['source']}.\n"
    return {"rows": rows, "best": best["setting"] if best else None, "markdown": text}


@command("bench/ab3dmot_peer.py")
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="bench/ab3dmot_peer.py", description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="kitti_tracking folder")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--split", choices=("dev", "heldout"), default="heldout")
    which.add_argument("--sequences", help="e.g. 0006-0010 or 0001,0004 (instead of --split)")
    parser.add_argument("--noise", default="default", help="a noise model, or all")
    parser.add_argument(
        "--settings", default="defaults", help="defaults, sweep, or a JSON list of settings"
    )
    parser.add_argument("--best-from", type=Path, help="a dev run's results.json: its choices too")
    parser.add_argument("--min-precision", type=float, default=0.95)
    parser.add_argument(
        "--headline", choices=tuple(SETS), default=HEADLINE, help="the set the table is of"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=1, help="CPU times: the least of N passes")
    parser.add_argument("--peer-venv", type=Path, default=PEER_VENV)
    parser.add_argument("--out", type=Path, default=Path("runs/ab3dmot_peer"))
    args = parser.parse_args(argv)
    if args.repeat < 1:
        raise ValueError(f"--repeat: expected at least 1, got {args.repeat}")
    noises = list(NOISE_MODELS) if args.noise == "all" else [args.noise]
    if any(n not in NOISE_MODELS for n in noises):
        raise ValueError(f"--noise: expected one of {', '.join(NOISE_MODELS)} or all")
    if args.settings == "defaults":
        settings = [DEFAULTS]
    elif args.settings == "sweep":
        settings = SWEEP
    else:
        settings = json.loads(Path(args.settings).read_text(encoding="utf-8"))
    chosen = {}
    if args.best_from is not None:
        dev = json.loads(args.best_from.read_text(encoding="utf-8"))
        chosen = {n: dev["noise"][n]["best"] for n in noises if dev["noise"].get(n, {}).get("best")}
    python = peer_python(args.peer_venv)
    names = available_sequences(args.data, args.sequences, SPLITS[args.split])
    report, found = "", {}
    for noise_name in noises:
        mine = list(settings)
        if noise_name in chosen:
            best = chosen[noise_name]
            mine.append({**best, "name": f"{best.get('name', '?')} (best on dev)"})
        found[noise_name] = run_noise(
            args.data,
            names,
            noise_name,
            mine,
            python,
            args.seed,
            args.min_precision,
            repeat=args.repeat,
            headline=args.headline,
        )
        print(found[noise_name]["markdown"], flush=True)
        report += found[noise_name]["markdown"] + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.md").write_text(report, encoding="utf-8")
    summary = {
        "split": args.sequences or args.split,
        "sequences": names,
        "seed": args.seed,
        "min_precision": args.min_precision,
        "repeat": args.repeat,
        "headline": args.headline,
        "sets": {key: {"title": s.title, "describe": s.describe()} for key, s in SETS.items()},
        "noise": {n: {"rows": v["rows"], "best": v["best"]} for n, v in found.items()},
    }
    (args.out / "results.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    print(f"wrote {args.out / 'report.md'} and {args.out / 'results.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
