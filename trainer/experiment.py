"""The paper's experiment: self-training a monocular 3D detector with landmark-map labels.

The loop, per split (a split = its own unlabeled target sequences and held-out target
sequences, rendered with their own seeds — or given with ``data``):

1. the baseline (trained on the labeled ``source`` set) is exported and served;
2. the unlabeled target sequences are streamed into the service over HTTP, image + pose, one
   session each (score-weighted fusion), and once more with the recorded detections as
   fleet-side detections into sessions that fuse with the predicted σ;
3. the trainer pulls each session's labeled dataset from the service and fine-tunes the
   baseline on it mixed with the source set — and, as controls, on the network's own
   single-frame detections (naive), on the same detections with every heading left out
   (naive, no heading: the map's labels leave most headings out too, so this separates what
   leaving out a biased heading gains from what the map's boxes and depths gain) and on the
   ground truth (upper bound);
4. every model is exported and evaluated on the held-out target sequences; the proposed model
   is uploaded to the service and activated (hot swap).

The report (``report.md``, ``report.json``, PNG plots, a few frames with labels drawn) gives the
paper's depth and viewpoint tables, the per-interval tables, detection AP and the quality of
each label source against ground truth.

**Tried and left out (quick preset, seed 0, throw-away scripts): more data, and a second
round.**

* A second round of self-training. The round-1 proposed model detects the unlabeled sequences
  again, at the same threshold, into new sessions. The baseline is then fine-tuned on those
  labels.
  * The labels' recall doubles: 0.296 → 0.565 on split 0, 0.144 → 0.413 on split 1.
  * Their precision falls a little (0.911 → 0.850, 0.855 → 0.822), at the same AbsRel.
  * Yet the model is worse. AbsRel gap closed: 0.66 → 0.41 and 0.56 → 0.47. MedErr's:
    0.20 → −0.22 and 0.90 → 0.95. Split 1's AP: 0.494 → 0.453.
* Three times the unlabeled frames (240 a sequence) and twice the held-out frames did not
  help either. Proposed closed 0.39 / 0.31 (split 0) and 0.60 / 0.45 (split 1) of the
  AbsRel / MedErr gaps. The map labelled 0.160 and 0.143 of the cars, against naive's 0.147
  and 0.128.
* What limits the labels, in the 240-frame run (split 0, shares of the parked cars' frames):
  * 37 % belong to cars the baseline never detects at the service's threshold;
  * 20 % lie outside the frames a car was detected in. There the map does not extrapolate,
    as the car's motion is not ruled out. Ruling motion out always, and extrapolating up to
    30 frames, added 0.10 of recall (0.176 → 0.272), but at precision 0.75 against 0.84.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mapping.contracts.detections import Detection
from mapping.contracts.kitti import read_object_labels
from mapping.evaluation.metrics import MODERATE, Difficulty
from mapping.map.config import MapConfig
from service.client import Client
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.config import TrainConfig, get_config
from trainer.finetune import FinetuneConfig, finetune, pull_sessions
from trainer.fit import export, fit
from trainer.predictor import load_predictor
from trainer.selftrain import (
    LABEL_SOURCES,
    PosedSequence,
    label_quality,
    load_sequences,
    stream_sequence,
    with_estimated_headings,
    without_headings,
    write_object_dataset,
)
from trainer.service_process import ServiceProcess

__all__ = [
    "PRESETS",
    "BaselineConfig",
    "ExperimentConfig",
    "LabelingConfig",
    "WorldConfig",
    "make_config",
    "run_experiment",
]

SHIPPED_BASELINE = Path(__file__).resolve().parent / "assets" / "baseline_tiny.pt"


@dataclass
class WorldConfig:
    """The synthetic world the study renders when it is given no ``data``."""

    scale: float = 0.512  # images: KITTI's 1242×375 camera scaled by this
    source_frames: int = 400  # labeled source images (mixed into every fine-tuning)
    train_sequences: int = 3  # unlabeled target sequences per split (self-training)
    train_frames: int = 80  # frames per unlabeled sequence
    eval_sequences: int = 3  # held-out target sequences per split (evaluation only)
    eval_frames: int = 80  # frames per held-out sequence
    workers: int = 2  # rendering processes


def _baseline_train() -> TrainConfig:
    config = get_config("tiny")
    config.optim.epochs = 12
    return config


@dataclass
class BaselineConfig:
    """Where the baseline comes from: a given run, the shipped model, or trained here."""

    path: Path | None = None  # run dir / checkpoint of the baseline; None: see `shipped`
    shipped: bool = True  # without `path`: start from the shipped model rather than train one
    train: TrainConfig = field(default_factory=_baseline_train)  # if it is trained here


@dataclass
class LabelingConfig:
    """How the service turns the unlabeled sequences into labels (and the naive control)."""

    # The method runs the detector at a high threshold (high precision, low recall); naive
    # self-training keeps exactly those detections, the map fuses exactly those: the two label
    # sources differ only by what the map does with them.
    detector_threshold: float = 0.6  # score threshold of the service's detector
    naive_threshold: float = 0.6  # naive self-training keeps detections scoring ≥ this
    map: MapConfig = field(default_factory=MapConfig)  # the sessions' map settings
    # A simulated reviewer who knows the ground truth corrects the proposed labels through
    # the review API (the "reviewed" variant), in the first ``review_splits`` splits: what
    # review buys the model.
    review: bool = True
    review_splits: int = 1

    def map_options(self, weighting: str) -> dict[str, Any]:
        """The sessions' ``map`` options: the fields that differ from the map's defaults."""
        default = MapConfig().as_dict()
        chosen: dict[str, dict[str, Any]] = {}
        for group, values in self.map.as_dict().items():
            changed = {k: v for k, v in values.items() if v != default[group][k]}
            if changed:
                chosen[group] = changed
        chosen["fusion"] = {**chosen.get("fusion", {}), "weighting": weighting}
        return chosen


def _experiment_finetune() -> FinetuneConfig:
    config = FinetuneConfig(epoch_size=320)
    config.train.optim = dataclasses.replace(config.train.optim, epochs=3, lr=3e-4)
    return config


@dataclass
class ExperimentConfig:
    """Everything the experiment does; :func:`make_config` fills it in from a preset."""

    out: Path  # output folder (data, runs, service store, report)
    preset: str = "quick"  # name of the preset this came from (recorded in the report)
    data: Path | None = None  # None: render `world`; else a folder laid out as below
    splits: int = 2  # independent (train sequences, held-out sequences) splits
    seed: int = 0  # seed of the rendering (make_config gives the trainings the same)
    threads: int = 2  # onnxruntime threads (make_config gives the trainings the same)
    eval_threshold: float = 0.5  # operating point of the evaluation tables
    world: WorldConfig = field(default_factory=WorldConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    labeling: LabelingConfig = field(default_factory=LabelingConfig)
    finetune: FinetuneConfig = field(default_factory=_experiment_finetune)  # every variant's

    def as_dict(self) -> dict:
        return _jsonable(dataclasses.asdict(self))


def _jsonable(value):
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


# Map settings for the synthetic target's noisy single-frame estimates (chosen on the label
# quality of the splits' unlabeled sequences, never on held-out data): a landmark emits labels
# after 3 observations instead of 5 (the harder domain gives fewer confident ones per car),
# rejects observations beyond 2σ instead of 3σ, is hidden when nearer ones cover 60 % of it,
# and, while younger, also labels its own detections scoring ≥ 0.7 once two observations agree
# (split 1's moving cars often stay young: without it the map labelled fewer cars than naive).
# The source model reads the target's cars 2–16 % too far per sequence (mostly the haze: they
# look smaller); the map measures that factor from three or more triangulated parked cars and
# takes it out of its labels (label AbsRel 0.075 → 0.060 and 0.088 → 0.060). Moving
# landmarks are not labelled past their track's ends (motion.fit_extrapolation): on the
# splits' unlabeled sequences (seeds 0–2) that added 0.014–0.026 of recall but cost
# 0.006–0.021 of precision in 5 of the 6 splits: about 3 in 4 of the labels it added were
# right, fewer than of the map's other labels, and half of the false ones extended landmarks
# of the source model's false detections (on real KITTI trajectories with the simulated
# detectors, about 9 in 10 were right).
# It keeps the labels' earlier truncation limit (0.7; the map's default is now 1, every car in
# view): the study's labels stay those its tables were measured with.
SYNTHETIC_MAP_OPTIONS = {
    "fusion": {"outlier_threshold": 2.0},
    "motion": {"fit_extrapolation": False},
    "labels": {
        "min_observations": 3, "hide_coverage": 0.6, "passthrough_backed_score": 0.7,
        "max_truncated": 0.7,
    },
    "calibration": {"depth_scale_landmarks": 3},
}  # fmt: skip


def _quick(cfg: ExperimentConfig) -> None:
    """The README's `make demo` (4–10 min on 2 CPU cores by machine, README), from the shipped baseline."""
    cfg.labeling.map = MapConfig.from_dict(SYNTHETIC_MAP_OPTIONS)


def _full(cfg: ExperimentConfig) -> None:
    """For a bigger machine or a GPU: more data, longer fine-tuning, the baseline trained here."""
    cfg.world = dataclasses.replace(
        cfg.world,
        source_frames=4000,
        train_sequences=8,
        train_frames=200,
        eval_sequences=4,
        eval_frames=150,
    )
    cfg.finetune.epoch_size = 4000
    cfg.finetune.train.optim.epochs = 12
    cfg.baseline.train.optim.epochs = 30
    cfg.baseline.shipped = False
    cfg.labeling.map = MapConfig.from_dict(SYNTHETIC_MAP_OPTIONS)


def _smoke(cfg: ExperimentConfig) -> None:
    """The test suite's smoke run: tiny sizes, one split, a couple of minutes."""
    cfg.splits = 1
    cfg.world = dataclasses.replace(
        cfg.world,
        source_frames=24,
        train_sequences=1,
        train_frames=16,
        eval_sequences=1,
        eval_frames=8,
        scale=0.25,
    )
    cfg.finetune.epoch_size = 16
    cfg.finetune.train.optim.epochs = 1
    cfg.baseline.train.optim.epochs = 1
    cfg.baseline.shipped = False


PRESETS: dict[str, Callable[[ExperimentConfig], None]] = {
    "quick": _quick,
    "full": _full,
    "smoke": _smoke,
}


def make_config(
    preset: str,
    out: Path,
    *,
    data: Path | None = None,
    baseline: Path | None = None,
    splits: int | None = None,
    seed: int | None = None,
    finetune_epochs: int | None = None,
    threads: int | None = None,
    workers: int | None = None,
    map_config: MapConfig | None = None,
) -> ExperimentConfig:
    """The preset's configuration with the given overrides (None: the preset's).

    With ``data`` the map keeps its defaults (the presets' map settings are tuned for the
    synthetic world) unless ``map_config`` is given.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown {preset!r}; expected one of {sorted(PRESETS)}")
    cfg = ExperimentConfig(out=Path(out), preset=preset)
    PRESETS[preset](cfg)
    if data is not None:
        cfg.data = Path(data)
        cfg.labeling.map = MapConfig()
    if map_config is not None:
        cfg.labeling.map = map_config
    if baseline is not None:
        cfg.baseline.path = Path(baseline)
    if splits is not None:
        cfg.splits = splits
    if finetune_epochs is not None:
        cfg.finetune.train.optim.epochs = finetune_epochs
    if workers is not None:
        cfg.world.workers = workers
    cfg.seed = cfg.seed if seed is None else seed
    cfg.threads = cfg.threads if threads is None else threads
    for train in (cfg.baseline.train, cfg.finetune.train):
        train.seed, train.threads = cfg.seed, cfg.threads
    return cfg


class _Clock:
    """Progress lines with elapsed time (the experiment is long; people watch it)."""

    def __init__(self) -> None:
        self.start = time.monotonic()

    def __call__(self, message: str) -> None:
        elapsed = time.monotonic() - self.start
        print(f"[experiment {elapsed / 60:5.1f} min] {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------


def _rendered(folder: Path, kind: str, domain: str, seed: int, camera, **params) -> bool:
    """True if ``folder`` holds data rendered by this generator with these settings; a folder
    left by another version or another preset is removed (rendered again, not reused)."""
    from trainer.synth.domains import get_domain
    from trainer.synth.writers import manifest_matches

    if manifest_matches(folder, kind, get_domain(domain), seed, camera, **params):
        return True
    if (folder / "manifest.json").is_file():
        shutil.rmtree(folder)
    return False


def _render_data(cfg: ExperimentConfig, root: Path, say: _Clock) -> None:
    """Renders the synthetic world in the layout :func:`_data_dirs` expects."""
    from trainer.synth import kitti_camera
    from trainer.synth.writers import write_dataset, write_sequences

    camera = kitti_camera().scaled(cfg.world.scale)
    if not _rendered(
        root / "source", "dataset", "source", cfg.seed, camera, frames=cfg.world.source_frames
    ):
        say(
            f"rendering {cfg.world.source_frames} labeled source images ({camera.width}×{camera.height})"
        )
        write_dataset(
            root / "source",
            "source",
            cfg.world.source_frames,
            cfg.seed,
            camera,
            workers=cfg.world.workers,
            progress=True,
        )
    for s in range(cfg.splits):
        for part, count, frames, offset in (
            ("train", cfg.world.train_sequences, cfg.world.train_frames, 1000),
            ("eval", cfg.world.eval_sequences, cfg.world.eval_frames, 2000),
        ):
            folder = root / f"split{s}" / f"target_{part}"
            seed = cfg.seed + offset + 97 * s
            if _rendered(folder, "sequences", "target", seed, camera, count=count, frames=frames):
                continue
            say(f"split {s}: rendering {count} target {part} sequences × {frames} frames")
            write_sequences(
                folder,
                "target",
                count,
                frames,
                seed,
                camera,
                workers=cfg.world.workers,
                progress=True,
            )


def _data_dirs(root: Path, split: int) -> tuple[Path, Path, Path]:
    """(source object dir, target train sequences dir, target eval sequences dir)."""
    source = root / "source"
    train, held_out = (
        root / f"split{split}" / "target_train",
        root / f"split{split}" / "target_eval",
    )
    for path in (source, train, held_out):
        if not path.is_dir():
            raise ValueError(
                f"{path}: missing; --data must hold source/ (KITTI object layout) and "
                f"splitN/target_train/, splitN/target_eval/ (KITTI odometry layout)"
            )
    return source, train, held_out


# ---------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------


def _train_baseline(run: Path, source: Path, cfg: ExperimentConfig) -> Path:
    resume = (run / CHECKPOINT_NAME).is_file()
    return fit(cfg.baseline.train, [source], run, resume=resume).dir


def moderate_for(height: int) -> Difficulty:
    """KITTI's moderate cars for images ``height`` px high: 25 px at KITTI's 375 px, scaled.

    The synthetic world renders KITTI's camera scaled down (0.512: 636×192, the network's
    input); an unscaled 25 px threshold would keep only cars nearer than about 22 m there.
    """
    return dataclasses.replace(MODERATE, min_height=MODERATE.min_height * height / 375.0)


def _evaluate(model: Path, eval_dir: Path, cfg: ExperimentConfig) -> dict:
    """The paper's tables for ``model`` on ``eval_dir`` (moderate cars at the images' scale)."""
    from trainer.data import KittiObjectDataset
    from trainer.engine import evaluate

    predict, spec, _ = load_predictor(str(model), cfg.threads)
    dataset = KittiObjectDataset(eval_dir, spec, train=False)
    # Every image of a set has the same size: KITTI's moderate cars at that scale.
    difficulty = moderate_for(dataset.frames[0].camera.height) if dataset.frames else MODERATE
    result = evaluate(
        predict, dataset, spec, score_threshold=cfg.eval_threshold, difficulty=difficulty
    )
    out = result.as_dict()
    out["tables"] = result.operating.as_dict()
    out["pairs"] = {k: v.tolist() for k, v in result.pairs.items()}
    out["min_height_px"] = difficulty.min_height
    return out


def common_set(results: dict[str, dict]) -> dict[str, dict]:
    """Depth and viewpoint tables of every model over the cars that *every* model detects.

    Each model's own tables average over the cars it detects at the operating threshold; a
    model that detects more (harder, farther) cars is judged on a harder set. Over the common
    set the models are compared car for car.
    """
    from mapping.evaluation.metrics import depth_metrics, viewpoint_metrics

    index = {v: {c: k for k, c in enumerate(r["pairs"]["car"])} for v, r in results.items()}
    common = sorted(set.intersection(*(set(i) for i in index.values()))) if index else []
    out = {}
    for v, r in results.items():
        rows = [index[v][c] for c in common]
        pick = {key: np.array([r["pairs"][key][k] for k in rows]) for key in r["pairs"]}
        out[v] = {
            "cars": len(common),
            "depth": depth_metrics(pick["pred_z"], pick["gt_z"]),
            "viewpoint": viewpoint_metrics(pick["pred_alpha"], pick["gt_alpha"]),
        }
    return out


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


def _read_label_dir(folder: Path, count: int) -> dict[int, list[Detection]]:
    return {
        k: read_object_labels(folder / "label_2" / f"{k:06d}.txt")
        for k in range(count)
        if (folder / "label_2" / f"{k:06d}.txt").is_file()
    }


def _ticker(bar: tqdm) -> Callable[[int], None]:
    """``on_frame`` for :func:`stream_sequence`: one step of ``bar`` per acknowledged frame."""

    def tick(_: int) -> None:
        bar.update()

    return tick


def _label_sets(
    client: Client,
    seqs: list[PosedSequence],
    split_dir: Path,
    cfg: ExperimentConfig,
    say: _Clock,
    review: bool = False,
) -> tuple[dict[str, list[Path]], dict[str, list[dict]], list[dict]]:
    """Streams the sequences through the service; returns (training dirs, labels) per source
    and what the simulated reviewer did on each sequence (the "reviewed" source)."""
    options = {"score_threshold": cfg.labeling.detector_threshold}
    dirs: dict[str, list[Path]] = {k: [] for k in LABEL_SOURCES}
    labels: dict[str, list[dict]] = {k: [] for k in dirs}
    reviews: list[dict] = []
    for seq in seqs:
        bar = tqdm(  # on a terminal only (disable=None); a log gets the stage lines
            total=2 * len(seq),
            desc=f"stream seq {seq.name}",
            unit="frame",
            leave=False,
            disable=None,
        )
        score_opts = {**options, "map": cfg.labeling.map_options("score")}
        sid, dets = stream_sequence(
            client,
            seq,
            f"{split_dir.name}-{seq.name}-score",
            score_opts,
            on_frame=_ticker(bar),
        )
        sigma_opts = {**options, "map": cfg.labeling.map_options("sigma")}
        sid_sigma, _ = stream_sequence(
            client,
            seq,
            f"{split_dir.name}-{seq.name}-sigma",
            sigma_opts,
            detections=dets,
            on_frame=_ticker(bar),
        )
        bar.close()
        for source, session in (("proposed", sid), ("proposed_sigma", sid_sigma)):
            pulled = split_dir / "pulled" / f"{source}-{seq.name}"
            for stale in (pulled, split_dir / "pulled" / session):
                if stale.exists():
                    shutil.rmtree(stale)
            pull_sessions(client, [session], split_dir / "pulled")[0].rename(pulled)
            say(f"pulled the {source} labels of sequence {seq.name} from session {session}")
            dirs[source].append(pulled)
            labels[source].append(_read_label_dir(pulled, len(seq)))
        if review and seq.ground_truth is not None:
            pulled, outcome = _reviewed(client, sid, seq, split_dir, cfg, say)
            dirs["reviewed"].append(pulled)
            labels["reviewed"].append(_read_label_dir(pulled, len(seq)))
            reviews.append(outcome)
        naive = {
            k: [d for d in v if (d.score or 0) >= cfg.labeling.naive_threshold]
            for k, v in dets.items()
        }
        labels["naive"].append(naive)
        labels["naive_no_heading"].append(without_headings(naive))
        if seq.ground_truth is not None:
            labels["upper"].append(seq.ground_truth)
    for source in ("naive", "naive_no_heading", "upper"):
        if len(labels[source]) == len(seqs):
            dirs[source] = [
                write_object_dataset(split_dir / f"labels_{source}", seqs, labels[source])
            ]
    return dirs, labels, reviews


def _reviewed(
    client: Client,
    session: str,
    seq: PosedSequence,
    split_dir: Path,
    cfg: ExperimentConfig,
    say: _Clock,
) -> tuple[Path, dict]:
    """The proposed session's labels after a simulated reviewer who knows the ground truth
    corrected them through the review API (:mod:`mapping.benchmark.reviewer`: the fewest
    corrections it finds to recall ≥ 0.95 at precision ≥ 0.99, on the cars the study scores
    its labels on, :func:`moderate_for`: these sessions label no car truncated beyond 0.7, so
    some of the cars "all in view" holds are never labelled). Frames of a drive
    it brought to that target are marked reviewed, so they train with background loss."""
    from mapping.benchmark.reviewer import Reviewer, Target

    assert seq.ground_truth is not None
    config = MapConfig().updated(cfg.labeling.map_options("score"))
    outcome = Reviewer(
        client, session, seq.camera, np.asarray(seq.T_world_cam), seq.ground_truth,
        {t for t, m in seq.moving.items() if m},
        Target(difficulty=moderate_for(seq.camera.height)),
        min_depth=config.labels.min_depth, max_range=config.association.max_range,
        nms_iou=config.labels.nms_iou, max_truncated=config.labels.max_truncated, read_all=False,
    ).run()  # fmt: skip
    if outcome.reached:
        version = client.all_labels(session, 0, 0)["version"]
        client.correct(session, "mark_reviewed", version, "simulated-reviewer",
                       frames=[0, len(seq) - 1])  # fmt: skip
    ops = dict(outcome.by_op())
    say(f"reviewed sequence {seq.name}: {len(outcome.corrections)} corrections {ops}, "
        f"target {'reached' if outcome.reached else 'not reached (' + outcome.stopped + ')'}")  # fmt: skip
    pulled = split_dir / "pulled" / f"reviewed-{seq.name}"
    for stale in (pulled, split_dir / "pulled" / session):
        if stale.exists():
            shutil.rmtree(stale)
    pull_sessions(client, [session], split_dir / "pulled")[0].rename(pulled)
    summary = {"sequence": seq.name, "corrections": len(outcome.corrections), "by_op": ops,
               "reached": outcome.reached, "stopped": outcome.stopped,
               "start": list(outcome.start), "end": list(outcome.end)}  # fmt: skip
    return pulled, summary


def run_experiment(cfg: ExperimentConfig) -> dict:
    """Runs the whole study; writes the report into ``cfg.out``; returns the report dict."""
    from trainer.report import write_report

    say = _Clock()
    cfg.out.mkdir(parents=True, exist_ok=True)
    root = cfg.data or (cfg.out / "data")
    if cfg.data is None:
        _render_data(cfg, root, say)
    source_dir = _data_dirs(root, 0)[0]
    baseline = _baseline(cfg, source_dir, say)
    models = cfg.out / "models"
    baseline_onnx = export(baseline, models / "baseline.onnx")
    report: dict = {"config": cfg.as_dict(), "splits": []}
    # The service's store and the fine-tuning runs belong to this run: a previous run's
    # activated model or checkpoints must not stand in for this run's.
    shutil.rmtree(cfg.out / "service", ignore_errors=True)
    with ServiceProcess(cfg.out / "service", model=baseline_onnx) as svc:
        client = Client(svc.url, api_key=svc.api_key)
        say(f"service up at {svc.url}")
        for s in range(cfg.splits):
            split = _Split(cfg, root, s, baseline, baseline_onnx, source_dir, say)
            report["splits"].append(split.run(client))
        proposed = models / "split0-proposed.onnx"
        if proposed.is_file():
            uploaded = client.upload_model(proposed, name="split0-proposed")
            client.activate_model(uploaded["version"])
            active = client.models().get("active")
            report["service_model"] = {"uploaded": uploaded, "active": active}
            say(f"activated the proposed model in the service: version {uploaded['version']}")
    write_report(cfg.out, report, root)
    say(f"report: {cfg.out / 'report.md'}")
    return report


def _baseline(cfg: ExperimentConfig, source_dir: Path, say) -> Path:
    """The baseline run or checkpoint: given, the shipped model, or trained here."""
    if cfg.baseline.path is not None:
        return cfg.baseline.path
    if cfg.baseline.shipped and SHIPPED_BASELINE.is_file():
        say(f"baseline: the shipped model {SHIPPED_BASELINE.name}")
        return SHIPPED_BASELINE
    epochs = cfg.baseline.train.optim.epochs
    say(f"training the baseline on {source_dir} ({epochs} epochs)")
    return _train_baseline(cfg.out / "runs" / "baseline", source_dir, cfg)


@dataclass
class _Split:
    """One split of the study: its label sets, their quality, and the fine-tuned models."""

    cfg: ExperimentConfig
    root: Path
    index: int
    baseline: Path
    baseline_onnx: Path
    source_dir: Path
    say: Any

    def run(self, client: Client) -> dict:
        """Streams the split's training sequences, fine-tunes each variant, evaluates all."""
        cfg, s, say = self.cfg, self.index, self.say
        _, train_dir, eval_dir = _data_dirs(self.root, s)
        split_dir = cfg.out / f"split{s}"
        seqs, held_out = load_sequences(train_dir), load_sequences(eval_dir)
        truths = [q.ground_truth for q in held_out if q.ground_truth is not None]
        if len(truths) != len(held_out):
            raise ValueError(f"{eval_dir}: held-out sequences need ground_truth/ to evaluate")
        eval_set = write_object_dataset(split_dir / "eval", held_out, truths)
        say(f"split {s}: streaming {len(seqs)} sequences into the service")
        review = cfg.labeling.review and s < cfg.labeling.review_splits
        dirs, labels, reviews = _label_sets(client, seqs, split_dir, cfg, say, review)
        quality = _label_quality(seqs, labels)
        results = {"baseline": _evaluate(self.baseline_onnx, eval_set, cfg)}
        say(f"split {s}: baseline AP {results['baseline']['ap']:.3f}")
        for variant in LABEL_SOURCES:
            if dirs[variant]:
                results[variant] = self._finetuned(variant, dirs[variant], split_dir, eval_set)
        return {
            "split": s,
            "results": results,
            "label_quality": quality,
            "common": common_set(results),
            "eval_frames": sum(len(q) for q in held_out),
            "review": reviews,
        }

    def _finetuned(self, variant: str, label_dirs, split_dir: Path, eval_set: Path) -> dict:
        """Fine-tunes the baseline on ``variant``'s labels, exports and evaluates it."""
        cfg, s, say = self.cfg, self.index, self.say
        say(f"split {s}: fine-tuning '{variant}' on {len(label_dirs)} label set(s)")
        shutil.rmtree(split_dir / "runs" / variant, ignore_errors=True)
        run = finetune(
            self.baseline,
            [self.source_dir],
            label_dirs,
            split_dir / "runs" / variant,
            cfg.finetune,
            labels_complete=variant == "upper",  # ground truth labels every car
        )
        onnx_path = export(run, cfg.out / "models" / f"split{s}-{variant}.onnx")
        result = _evaluate(onnx_path, eval_set, cfg)
        say(
            f"split {s}: {variant}: AP {result['ap']:.3f}, "
            f"AbsRel {result['depth']['abs_rel']:.3f}, "
            f"MedErr {result['viewpoint']['med_err_deg']:.1f}°"
        )
        return result


def _label_quality(seqs, labels: dict[str, list]) -> dict:
    """Each label set's quality against the training sequences' ground truth (where they
    have it), with its viewpoint also as the estimated headings would give it."""
    quality: dict = {}
    if not all(q.ground_truth is not None for q in seqs):
        return quality
    difficulty = moderate_for(seqs[0].camera.height)
    for k, v in labels.items():
        if not v or k == "naive_no_heading":  # the control: naive, less headings
            continue
        quality[k] = label_quality(seqs, v, difficulty).as_dict()
        estimated = [with_estimated_headings(x) for x in v]
        quality[k]["viewpoint_estimated"] = label_quality(seqs, estimated, difficulty).viewpoint
    return quality
