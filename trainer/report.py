"""The experiment's report: markdown tables, PNG plots and frames with their labels drawn."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from mapping.contracts.detections import UNKNOWN_ALPHA, Detection
from mapping.contracts.kitti import read_object_labels
from mapping.evaluation.drawing import draw_box_3d

__all__ = [
    "common_table",
    "draw_label",
    "heading_vouched",
    "nan_to_none",
    "split_gap_table",
    "summary_table",
    "write_report",
]

NAMES = {
    "baseline": "baseline (source only)",
    "naive": "naive self-training",
    "naive_no_heading": "naive, headings left out (control)",
    "proposed": "proposed (map, score-weighted)",
    "proposed_sigma": "proposed + uncertainty (σ-weighted)",
    "reviewed": "proposed, reviewed (a simulated reviewer's corrections)",
    "upper": "upper bound (ground truth)",
}

# Axis labels of the plots: short enough not to overlap under their bars.
SHORT_NAMES = {
    "baseline": "baseline",
    "naive": "naive",
    "naive_no_heading": "naive, no heading",
    "proposed": "proposed",
    "proposed_sigma": "proposed σ",
    "reviewed": "reviewed",
    "upper": "upper bound",
}


def _f(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def _mean(report: dict, variant: str, key: tuple[str, str], part: str = "results") -> float:
    """Mean over splits of ``split[part][variant][key]`` (``part``: "results" or "common")."""
    values = [
        s[part][variant][key[0]][key[1]]
        for s in report["splits"]
        if variant in s.get(part, {}) and s[part][variant][key[0]][key[1]] is not None
    ]
    return float(np.mean(values)) if values else float("nan")


def _closed(b: float | None, v: float | None, u: float | None) -> float:
    """The share (b − v) / (b − u) of the baseline → upper-bound gap a model closes; NaN
    where a value is missing or there is no gap."""
    if b is None or v is None or u is None or not math.isfinite(b - u) or abs(b - u) <= 1e-9:
        return float("nan")
    return (b - v) / (b - u)


def _gap(report: dict, key: tuple[str, str], variant: str, part: str = "results") -> float:
    """The gap closed, over the splits ``variant`` ran in (its baseline and upper bound
    those splits' too)."""
    ran = {"splits": [s for s in report["splits"] if variant in s.get(part, {})]}
    return _closed(*(_mean(ran, x, key, part) for x in ("baseline", variant, "upper")))


def _table_cells(report: dict, variant: str, part: str = "results") -> str:
    """The depth, viewpoint and gap-closed cells of ``variant``'s summary row."""
    return (
        f"{_f(_mean(report, variant, ('depth', 'delta_1.25'), part))} | "
        f"{_f(_mean(report, variant, ('depth', 'abs_rel'), part))} | "
        f"{_f(_mean(report, variant, ('depth', 'rmse'), part), 2)} | "
        f"{_f(_mean(report, variant, ('viewpoint', 'acc_pi_6'), part))} | "
        f"{_f(_mean(report, variant, ('viewpoint', 'med_err_deg'), part), 1)} | "
        f"{_f(_gap(report, ('depth', 'abs_rel'), variant, part), 2)} | "
        f"{_f(_gap(report, ('viewpoint', 'med_err_deg'), variant, part), 2)} |"
    )


def _split_gap(results: dict, key: tuple[str, str], variant: str) -> float:
    """The share of one split's baseline → upper-bound gap that ``variant`` closes."""
    try:
        return _closed(*(results[x][key[0]][key[1]] for x in ("baseline", variant, "upper")))
    except KeyError:
        return float("nan")


def split_gap_table(report: dict) -> str:
    """Per split, the gap each fine-tuned model closes, MedErr also with π flips folded (so
    that a reader sees which part of a heading gap is front/back and which is the axis), and
    both gaps again over the cars every model detects (``common``: a model that detects more,
    harder cars is judged on a harder set in its own tables)."""
    lines = [
        "| split | model | gap closed AbsRel | gap closed MedErr | baseline → upper MedErr (°) "
        "| gap closed MedErr π-folded | baseline → upper MedErr π-folded (°) "
        "| same cars: gap closed AbsRel / MedErr |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    depth, heading = ("depth", "abs_rel"), ("viewpoint", "med_err_deg")
    folded = ("viewpoint", "med_err_folded_deg")
    for split in report["splits"]:
        r = split["results"]
        if "baseline" not in r or "upper" not in r:
            continue
        span, span_folded = (
            " → ".join(_f(r[x]["viewpoint"].get(metric), 1) for x in ("baseline", "upper"))
            for metric in ("med_err_deg", "med_err_folded_deg")
        )
        common = split.get("common") or {}
        for v in (v for v in NAMES if v not in ("baseline", "upper") and v in r):
            same = " / ".join(_f(_split_gap(common, key, v), 2) for key in (depth, heading))
            lines.append(
                f"| {split['split']} | {NAMES[v]} | {_f(_split_gap(r, depth, v), 2)} | "
                f"{_f(_split_gap(r, heading, v), 2)} | {span} | "
                f"{_f(_split_gap(r, folded, v), 2)} | {span_folded} | {same} |"
            )
    return "\n".join(lines) + "\n"


def summary_table(report: dict) -> str:
    """Mean over splits of the headline figures, and the share of the gap each closes."""
    lines = [
        "| model | AP ↑ | δ<1.25 ↑ | AbsRel ↓ | RMSE ↓ | Acc_π/6 ↑ | MedErr (°) ↓ | "
        "gap closed AbsRel | gap closed MedErr |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    present = [v for v in NAMES if any(v in s["results"] for s in report["splits"])]
    for v in present:
        ap = np.mean([s["results"][v]["ap"] for s in report["splits"] if v in s["results"]])
        splits = [str(s["split"]) for s in report["splits"] if v in s["results"]]
        only = "" if len(splits) == len(report["splits"]) else f" (split {', '.join(splits)} only)"
        lines.append(f"| {NAMES[v]}{only} | {_f(ap)} | {_table_cells(report, v)}")
    return "\n".join(lines) + "\n"


def common_table(report: dict) -> str:
    """Mean over splits of depth and viewpoint over the cars every model detects (see
    :func:`trainer.experiment.common_set`), and the share of the gap each model closes."""
    if not all(s.get("common") for s in report["splits"]):
        return ""
    cars = " + ".join(str(next(iter(s["common"].values()))["cars"]) for s in report["splits"])
    lines = [
        f"| model ({cars} cars) | δ<1.25 ↑ | AbsRel ↓ | RMSE ↓ | Acc_π/6 ↑ | MedErr (°) ↓ | "
        "gap closed AbsRel | gap closed MedErr |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for v in [v for v in NAMES if all(v in s["common"] for s in report["splits"])]:
        lines.append(f"| {NAMES[v]} | {_table_cells(report, v, 'common')}")
    return "\n".join(lines) + "\n"


def _model_table(results: dict) -> str:
    lines = [
        "| model | AP | recall | precision | δ<1.25 | AbsRel | SqRel | RMSE | RMSElog | "
        "Acc_π/4 | Acc_π/6 | MedErr (°) | MedErr π-folded (°) | flipped |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for v, r in results.items():
        d, vp = r["depth"], r["viewpoint"]
        lines.append(
            f"| {NAMES.get(v, v)} | {_f(r['ap'])} | {_f(r['recall'])} | {_f(r['precision'])} | "
            f"{_f(d['delta_1.25'])} | {_f(d['abs_rel'])} | {_f(d['sq_rel'])} | "
            f"{_f(d['rmse'], 2)} | {_f(d['rmse_log'])} | {_f(vp['acc_pi_4'])} | "
            f"{_f(vp['acc_pi_6'])} | {_f(vp['med_err_deg'], 1)} | "
            f"{_f(vp.get('med_err_folded_deg'), 1)} | {_f(vp.get('flip_rate'))} |"
        )
    return "\n".join(lines) + "\n"


def _interval_table(results: dict) -> str:
    intervals = [row["interval"] for row in next(iter(results.values()))["tables"]["per_interval"]]
    head = "| model | " + " | ".join(f"{i} m AbsRel / MedErr°" for i in intervals) + " |"
    lines = [head, "|---|" + "---:|" * len(intervals)]
    for v, r in results.items():
        cells = [
            f"{_f(row['abs_rel'])} / {_f(row['med_err_deg'], 1)}"
            for row in r["tables"]["per_interval"]
        ]
        lines.append(f"| {NAMES.get(v, v)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _quality_table(quality: dict) -> str:
    lines = [
        "| labels | frames | labels | recall | precision | static recall | moving recall | "
        "δ<1.25 | AbsRel | RMSE | with heading | Acc_π/6 | MedErr (°) | MedErr, all estimates (°) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for source, q in quality.items():
        g = q.get("groups", {})
        # Viewpoint figures are over the true positives whose heading the labels vouch for.
        with_heading = q["viewpoint"].get("count", 0) / q["tp"] if q.get("tp") else None
        lines.append(
            f"| {NAMES.get(source, source)} | {q['n_frames']} | {q['n_pred']} | "
            f"{_f(q['recall'])} | {_f(q['precision'])} | "
            f"{_f(g.get('static', {}).get('recall'))} | {_f(g.get('moving', {}).get('recall'))} | "
            f"{_f(q['depth']['delta_1.25'])} | {_f(q['depth']['abs_rel'])} | "
            f"{_f(q['depth']['rmse'], 2)} | {_f(with_heading)} | {_f(q['viewpoint']['acc_pi_6'])} | "
            f"{_f(q['viewpoint']['med_err_deg'], 1)} | "
            f"{_f(q.get('viewpoint_estimated', {}).get('med_err_deg'), 1)} |"
        )
    return "\n".join(lines) + "\n"


def _metric(result: dict | None, key: tuple[str, str | None]) -> float | None:
    """One metric of a variant's result (None: the variant did not run in that split, as
    "reviewed" beyond ``labeling.review_splits``)."""
    if result is None:
        return None
    return result[key[0]] if key[1] is None else result[key[0]][key[1]]


def _plots(out: Path, report: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    variants = [v for v in NAMES if v in report["splits"][0]["results"]]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, (key, label) in zip(
        axes,
        [
            (("depth", "abs_rel"), "AbsRel ↓"),
            (("viewpoint", "med_err_deg"), "MedErr (°) ↓"),
            (("ap", None), "AP ↑"),
        ],
        strict=True,
    ):
        width = 0.8 / max(len(report["splits"]), 1)
        for s, split in enumerate(report["splits"]):
            vals = [_metric(split["results"].get(v), key) for v in variants]
            vals = [np.nan if x is None else x for x in vals]
            ax.bar(np.arange(len(variants)) + s * width, vals, width, label=f"split {s}")
        ax.set_xticks(np.arange(len(variants)) + width * (len(report["splits"]) - 1) / 2)
        ax.set_xticklabels([SHORT_NAMES.get(v, v) for v in variants], rotation=30, ha="right")
        ax.set_title(label)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "metrics.png", dpi=110)
    plt.close(fig)
    names.append("metrics.png")

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for v in variants:
        rows = report["splits"][0]["results"][v]["tables"]["per_interval"]
        x = np.arange(len(rows))
        for ax, metric in zip(axes, ("abs_rel", "med_err_deg"), strict=True):
            ax.plot(x, [np.nan if r[metric] is None else r[metric] for r in rows], "o-", label=v)
            ax.set_xticks(x)
            ax.set_xticklabels([r["interval"] for r in rows])
            ax.set_xlabel("ground-truth depth (m)")
    axes[0].set_ylabel("AbsRel")
    axes[1].set_ylabel("MedErr (°)")
    axes[0].legend()
    fig.suptitle("split 0: error per 10 m interval")
    fig.tight_layout()
    fig.savefig(out / "error_vs_depth.png", dpi=110)
    plt.close(fig)
    names.append("error_vs_depth.png")
    return names


def heading_vouched(det: Detection) -> bool:
    """Whether a label's heading is vouched for (alpha −10, KITTI's "unknown", says not)."""
    return det.alpha != UNKNOWN_ALPHA and det.extra.get("heading_vouched", True) is not False


def _dashed(canvas, a, b, color, dash: int = 5) -> None:
    length = float(np.hypot(b[0] - a[0], b[1] - a[1]))
    steps = max(1, int(length // dash))
    for i in range(0, steps, 2):
        t0, t1 = i / steps, min(1.0, (i + 1) / steps)
        p = (round(a[0] + (b[0] - a[0]) * t0), round(a[1] + (b[1] - a[1]) * t0))
        q = (round(a[0] + (b[0] - a[0]) * t1), round(a[1] + (b[1] - a[1]) * t1))
        cv2.line(canvas, p, q, color, 1, cv2.LINE_AA)


def draw_label(canvas: np.ndarray, camera, det: Detection, color) -> None:
    """A label's 3D box: solid with its front face crossed where the heading is vouched for;
    dashed, without a front, where it is not (its box orientation is the detector's guess)."""
    if heading_vouched(det):
        draw_box_3d(canvas, camera, det, color)
        return
    from mapping.geometry.boxes import BOX_EDGES, box_corners
    from mapping.geometry.camera import project_points

    corners = box_corners(np.array(det.dims), np.array(det.location), det.rotation_y)
    uv, depth = project_points(camera.P, corners)
    uv = np.clip(np.nan_to_num(uv), -1e4, 1e4)
    for i, j in BOX_EDGES:
        if depth[i] > 0.1 and depth[j] > 0.1:
            _dashed(canvas, tuple(uv[i]), tuple(uv[j]), color)


def _fit_scale(text: str, width: int, scale: float = 0.45) -> float:
    """The font scale at which ``text`` fits ``width`` pixels (at most ``scale``)."""
    text_width = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
    return min(scale, scale * width / max(text_width, 1))


def _strip(lines: list[tuple[str, tuple[int, int, int]]], width: int) -> np.ndarray:
    """A dark strip holding one line of text per entry, each scaled to fit ``width``."""
    strip = np.full((18 * len(lines) + 4, width, 3), 32, dtype=np.uint8)
    for i, (text, color) in enumerate(lines):
        scale = _fit_scale(text, width - 16)
        cv2.putText(strip, text, (6, 16 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1,
                    cv2.LINE_AA)  # fmt: skip
    return strip


def _legend(width: int) -> np.ndarray:
    """A strip under the panels: what the colours and line styles mean."""
    grey = (220, 220, 220)
    strip = _strip(
        [
            ("white: ground truth, orange: naive, green: proposed", grey),
            ("solid box, front face crossed: heading vouched for", grey),
            ("dashed box, no front: heading not vouched for (alpha -10)", grey),
        ],
        width,
    )
    return strip


def _label_images(out: Path, split_dir: Path, count: int = 3) -> list[str]:
    """Frames of the first sequence of a split with true (white), naive (orange) and proposed
    (green) boxes, captioned with split, sequence and frame, and a legend."""
    from mapping.contracts.kitti import read_projection
    from mapping.geometry.camera import Camera

    naive, proposed = split_dir / "labels_naive", sorted((split_dir / "pulled").glob("proposed-*"))
    truth = split_dir / "labels_upper"
    if not naive.is_dir() or not proposed or not truth.is_dir():
        return []
    sequence = proposed[0].name.split("-", 1)[1]
    stems = sorted(p.stem for p in (naive / "label_2").glob("00*.txt"))
    picks = [stems[int(i)] for i in np.linspace(len(stems) * 0.2, len(stems) * 0.8, count)]
    names = []
    for stem in picks:
        image_path = next((naive / "image_2").glob(f"{stem}.*"))
        image = cv2.imread(str(image_path))
        if image is None:
            raise OSError(f"{image_path}: not a readable image")
        camera = Camera(
            read_projection(naive / "calib" / f"{stem}.txt"), image.shape[1], image.shape[0]
        )
        frame = int(stem[2:])
        panels = []
        for title, labels, color in (
            (
                "ground truth",
                read_object_labels(truth / "label_2" / f"{stem}.txt"),
                (255, 255, 255),
            ),
            ("naive", read_object_labels(naive / "label_2" / f"{stem}.txt"), (0, 165, 255)),
            (
                "proposed",
                read_object_labels(proposed[0] / "label_2" / f"{frame:06d}.txt"),
                (60, 220, 60),
            ),
        ):
            canvas = image.copy()
            cars = [d for d in labels if d.type == "Car"]
            for det in cars:
                draw_label(canvas, camera, det, color)
            unvouched = sum(not heading_vouched(d) for d in cars)
            split = split_dir.name.removeprefix("split")
            caption = f"split {split}, sequence {sequence}, frame {frame}: {title}, "
            caption += f"{len(cars)} cars ({unvouched} heading(s) not vouched for)"
            panels += [_strip([(caption, color)], canvas.shape[1]), canvas]
        name = f"labels_{stem}.png"
        cv2.imwrite(str(out / name), np.vstack([*panels, _legend(image.shape[1])]))
        names.append(name)
    return names


def _review_table(reviews: list[dict]) -> str:
    """Per sequence: the corrections the simulated reviewer made, by op, and the drive's
    recall / precision (IoU ≥ 0.7, every car in view) before and after."""

    def quality(tp: int, fp: int, scored: int) -> str:
        recall = tp / scored if scored else float("nan")
        precision = tp / (tp + fp) if tp + fp else float("nan")
        return f"{_f(recall)} / {_f(precision)}"

    rows = [
        "| sequence | corrections | by op | recall / precision before | after | target |",
        "|---|---:|---|---|---|---|",
    ]
    for r in reviews:
        ops = ", ".join(f"{k} {v}" for k, v in sorted(r["by_op"].items())) or "–"
        reached = "reached" if r["reached"] else f"not reached ({r['stopped']})"
        rows.append(f"| {r['sequence']} | {r['corrections']} | {ops} | {quality(*r['start'])} | "
                    f"{quality(*r['end'])} | {reached} |")  # fmt: skip
    rows += ["", "The reviewer knows the ground truth and makes the fewest corrections it finds "
             "(through the service's review API) to recall ≥ 0.95 at precision ≥ 0.99; the "
             "frames of a drive that reached it are marked reviewed and train with background "
             "loss (`reviewed`).", ""]  # fmt: skip
    return "\n".join(rows)


def write_report(out: Path, report: dict, data_root: Path) -> None:
    """Writes ``report.md``, ``report.json``, the plots and the label images into ``out``."""
    (out / "report.json").write_text(json.dumps(nan_to_none(report), indent=1) + "\n")
    cfg = report["config"]
    first = report["splits"][0]["results"]["baseline"] if report["splits"] else {}
    height = ""
    if "min_height_px" in first:
        height = f": box ≥ {first['min_height_px']:.1f} px, KITTI's 25 px at 375 px scaled"
    md = [
        "# Self-training with landmark-map labels",
        "",
        f"Preset `{cfg['preset']}`, {len(report['splits'])} split(s), seed {cfg['seed']}; data: "
        f"`{cfg['data'] or data_root}`. Every model is evaluated on held-out target sequences "
        f"that no fine-tuning saw (moderate cars{height}, 2D IoU ≥ 0.5; tables at score ≥ "
        f"{cfg['eval_threshold']}).",
        "",
        "## Summary (mean over splits)",
        "",
        summary_table(report),
        "Gap closed = (baseline − model) / (baseline − upper bound).",
        "",
        "### Per split",
        "",
        split_gap_table(report),
        "MedErr π-folded is the median of min(e, 180° − e): a car read front to back counts "
        'by its axis error only; "flipped" (per split tables) is the share of errors '
        "beyond 90°.",
        "",
    ]
    common = common_table(report)
    if common:
        md += [
            "### The same cars for every model",
            "",
            "Each model's own tables average over the cars it detects, so a model that detects "
            "more (farther, harder) cars is judged on a harder set. Here depth and viewpoint are "
            "measured over the held-out cars that every model detects (mean over splits):",
            "",
            common,
        ]
    for split in report["splits"]:
        s = split["split"]
        md += [f"## Split {s} ({split['eval_frames']} held-out frames)", "", "### Models", ""]
        md += [_model_table(split["results"]), "### Per 10 m interval (AbsRel / MedErr°)", ""]
        md += [_interval_table(split["results"])]
        if split.get("review"):
            md += ["### The simulated review", "", _review_table(split["review"])]
        if split["label_quality"]:
            md += ["### Label quality on the unlabeled sequences (vs. ground truth)", ""]
            md += [_quality_table(split["label_quality"])]
            md += [
                '"with heading": the share of true-positive labels whose heading the labels '
                "vouch for (by default the map vouches only for a heading its car's motion "
                "gave; `fusion.appearance_heading_views` opts in to fused appearance headings); "
                'Acc_π/6 and MedErr are over those; "all estimates" is the MedErr of every label\'s '
                "heading estimate (its `rotation_y`), vouched for or not.",
                "",
            ]
    if "service_model" in report:
        md += [
            f"The service's active model is now `{report['service_model']['active']}` "
            "(the proposed model of split 0, uploaded and hot-swapped).",
            "",
        ]
    images = _plots(out, report) + _label_images(out, out / "split0")
    md += ["## Figures", ""] + [f"![{n}]({n})" for n in images] + [""]
    (out / "report.md").write_text("\n".join(md), encoding="utf-8")


def nan_to_none(value):
    """Non-finite floats → None, recursively (JSON has no NaN or infinity)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [nan_to_none(v) for v in value]
    return value
