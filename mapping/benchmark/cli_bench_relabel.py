"""``selfsup3d bench-relabel``: the relabel benchmark (:mod:`mapping.benchmark.relabel_benchmark`) from the
command line: which sequences, which detector (a simulated noise model, or a real detector's
detection files with ``--detections``), which map settings, and where the report goes.

The report scores every set of :data:`mapping.evaluation.kitti_sets.SETS`
(:mod:`mapping.benchmark.set_scores`), the headline set (``--headline``, all in view by
default) first: an overview of the relabel per set, then each set's section; ``results.json``
and ``misses.json`` hold every set."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mapping.benchmark.relabel_benchmark import (
    BENCH_CONFIG,
    DEFAULT_DATA,
    SPLITS,
    available_sequences,
    image_sizes,
    parse_sequences,
    plot,
    run_lines,
    run_sequence,
)
from mapping.benchmark.set_scores import (
    misses_json,
    overview_markdown,
    results_json,
    score_sets,
    set_markdown,
    sets_note,
)
from mapping.benchmark.simulate import NOISE_MODELS
from mapping.evaluation.kitti_sets import HEADLINE, SETS
from selfsup3d.command import ArgumentParser, command

__all__ = ["main"]


@command("selfsup3d bench-relabel")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.detections is not None and args.noise is not None:
        raise ValueError("--noise: not with --detections (the detections are a real detector's)")
    names = available_sequences(args.data, args.sequences, SPLITS[args.split])
    files: dict[str, Path] = {}  # sequence → its detections (with --detections)
    if args.detections is not None:
        files = _with_detections(args.detections, names, explicit=args.sequences is not None)
        names = list(files)
    title = args.sequences  # the sequences, as the report's titles name them
    if title is None:
        split = SPLITS[args.split]
        title = split if names == parse_sequences(split) else ",".join(names)
    noise_name = None if args.detections is not None else args.noise or "default"
    noise = None if noise_name is None else NOISE_MODELS[noise_name]
    config = BENCH_CONFIG
    if args.config:
        config = config.updated(json.loads(args.config.read_text()))
    sizes = image_sizes(args.data)
    results = []
    for name in names:
        r = run_sequence(
            args.data,
            name,
            args.seed,
            config,
            noise,
            args.high,
            args.low,
            sizes.get(name, (1242, 375)),
            files.get(name),
        )
        results.append(r)
        line = f"sequence {name}: {r.n_frames} frames, {r.n_landmarks} landmarks"
        if r.road is not None:
            line += f" (road heading: {r.road})"
        print(f"{line}, {r.map_seconds:.2f} s", file=sys.stderr)
    sets = {args.headline: SETS[args.headline]} | SETS  # the headline first
    scores = score_sets(results, sets)
    source = (
        f"Detections from {args.detections}" if noise is None
        else f"Noise model {noise_name} ({noise.help})"
    )  # fmt: skip
    text = f"{source}; sequences {title}.\n\n{sets_note(scores)}\n{overview_markdown(scores)}"
    for s in scores.values():
        text += "\n" + set_markdown(s, results, args.low, args.high)
    text += "\n" + run_lines(results)
    headline = scores[args.headline]
    for method, ev in headline.table.items():
        text += "\n" + ev["all"].markdown(
            f"{method} ({headline.gt_set.title}, all cars, sequences {title})"
        )
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.md").write_text(text, encoding="utf-8")
    (args.out / "results.json").write_text(json.dumps(results_json(scores), indent=1))
    (args.out / "misses.json").write_text(json.dumps(misses_json(scores), indent=1))
    if plot(headline.table, args.out / "per_interval.png"):
        print(f"plot: {args.out / 'per_interval.png'}", file=sys.stderr)
    return 0


def _parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog="selfsup3d bench-relabel",
        description="The relabel benchmark on real KITTI tracking ground truth and camera "
        "trajectories, with a simulated detector or your own detections.",
        epilog="Without --sequences, every sequence of the --split that has calib/, poses/ and "
        "label_02/ files in --data is run, and the others are named and skipped; a sequence "
        "named in --sequences that lacks one of them is an error (exit 2). Tune on "
        "--split dev, report on --split heldout. The report scores cars (Van and DontCare "
        "ignored) in four sets: all in view (box >= 25 px, occlusion <= 2, any truncation), "
        "KITTI easy, moderate and hard (40 / 25 / 25 px, occlusion <= 0 / 1 / 2, truncation "
        "<= 0.15 / 0.30 / 0.50), each overall and for static and moving cars apart, with the "
        "share of ground-truth tracks labelled in >= 90 % of their frames in the set (IoU "
        ">= 0.5 and 0.7) and the missed cars by the map's reason; results.json and "
        "misses.json hold every set. KITTI tracking labels give truncation as a level: level 0 "
        "is within every set's limit, levels 1 and 2 (truncated by the image border) within "
        "all in view's only (mapping/evaluation/kitti_sets.py).",
    )
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="kitti_tracking folder")
    which = parser.add_mutually_exclusive_group()
    which.add_argument(
        "--sequences", help="e.g. 0000-0010 or 0001,0004 (default: those of --split in --data)"
    )
    which.add_argument(
        "--split",
        choices=tuple(SPLITS),
        default="all",
        help="dev = 0000-0005 (for tuning), heldout = 0006-0010 (for reports), all = 0000-0010",
    )
    parser.add_argument(
        "--headline",
        choices=tuple(SETS),
        default=HEADLINE,
        help="the set the report leads with, whose per-interval tables and plot it gives "
        f"(default: {HEADLINE}, every car in view: the set to tune on)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_relabel"))
    parser.add_argument("--high", type=float, default=0.7, help="single-frame high threshold")
    parser.add_argument("--low", type=float, default=0.3, help="single-frame low threshold")
    parser.add_argument("--config", type=Path, help="MapConfig fields (JSON) over BENCH_CONFIG")
    parser.add_argument(
        "--detections",
        type=Path,
        help="a real detector's detections instead of a simulated one's, for each sequence: "
        "DIR/SEQUENCE/NNNNNN.txt (KITTI object lines, score last) or DIR/SEQUENCE.txt (KITTI "
        "tracking layout), as relabel --detections reads them",
    )
    parser.add_argument(
        "--noise",
        choices=tuple(NOISE_MODELS),
        help="simulated noise model (default: default; mapping.benchmark.simulate.NOISE_MODELS): "
        # argparse formats help with %: a literal one is written %%.
        + "; ".join(f"{k}: {m.help}" for k, m in NOISE_MODELS.items()).replace("%", "%%"),
    )
    return parser


def _sequence_detections(folder: Path, name: str) -> Path | None:
    """Sequence ``name``'s detections in ``folder``: its folder ``NNNN/`` of per-frame files,
    or its KITTI tracking-layout file ``NNNN.txt`` (None: neither).

    Raises:
        ValueError: both are there (which one holds the detector's output is not ours to
            guess).
    """
    found = [path for path in (folder / name, folder / f"{name}.txt") if path.exists()]
    if len(found) == 2:
        raise ValueError(f"{folder}: both {name}/ and {name}.txt hold detections; keep one")
    return found[0] if found else None


def _with_detections(folder: Path, names: list[str], explicit: bool) -> dict[str, Path]:
    """The sequences of ``names`` that ``folder`` holds detections for, each with its
    detections (``folder/NNNN/`` or ``folder/NNNN.txt``), in the order of ``names``; a
    sequence named explicitly without them is an error, others are named and skipped."""
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder (--detections)")
    paths = {name: _sequence_detections(folder, name) for name in names}
    lacking = [name for name in names if paths[name] is None]
    if lacking and explicit:
        raise ValueError(
            f"{folder}: no detections of sequence {lacking[0]} "
            f"({folder / lacking[0]}/ or {folder / lacking[0]}.txt)"
        )
    found = {name: path for name, path in paths.items() if path is not None}
    if not found:
        raise ValueError(
            f"{folder}: no sequence folder NNNN/ or tracking file NNNN.txt of {', '.join(names)}"
        )
    if lacking:
        print(
            f"selfsup3d bench-relabel: skipping {len(lacking)} sequence(s) without detections in "
            f"{folder}: {', '.join(lacking)}",
            file=sys.stderr,
        )
    return found
