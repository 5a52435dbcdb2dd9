"""KITTI object datasets, augmentation, target assignment and weighted mixing.

A dataset directory holds the KITTI object layout — ``image_2/NNNNNN.png`` (or ``.jpg``),
``label_2/NNNNNN.txt``, ``calib/NNNNNN.txt`` (``P2``) — directly or under ``training/``.

Training samples go through: letterbox into the network input (the deployment
:func:`mapping.contracts.decoding.letterbox_uint8`, cached per image), an optional horizontal flip that
mirrors the world too (``x → −x``, ``rotation_y → π − rotation_y``, ``alpha → π − alpha``
(an unknown ``alpha``, −10, stays),
principal point and stereo offset mirrored), an optional zoom (which changes the effective focal
length, so depth stays consistent through the focal normalisation), photometric jitter, and
target assignment (:func:`trainer.coder.encode`). Augmentation randomness comes from a seed the
sampler draws, so a run is reproducible whatever the number of workers.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from mapping.contracts.decoding import Letterbox, letterbox_uint8, preprocess
from mapping.contracts.detections import Detection, heading_known
from mapping.contracts.kitti import KittiFormatError, read_object_labels, read_projection
from mapping.contracts.model_spec import ModelSpec
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import wrap_angle
from trainer.coder import encode, labels_to_objects
from trainer.config import DataConfig

__all__ = [
    "DatasetError",
    "KittiObjectDataset",
    "MixedDataset",
    "MixedSampler",
    "collate",
    "collate_eval",
    "data_fingerprint",
    "kmeans_anchors",
    "mirror_camera",
    "mirror_labels",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
IGNORE_TYPES = ("DontCare", "Van", "Truck", "Tram", "Misc")


class DatasetError(ValueError):
    """A dataset directory that cannot be used; the message names the path."""


@dataclass(frozen=True)
class Frame:
    """One image of a dataset: its files, camera and labels."""

    frame_id: str
    image_path: Path
    camera: Camera
    labels: tuple[Detection, ...]


def _resolve_root(root: Path) -> Path:
    if (root / "training" / "image_2").is_dir() and not (root / "image_2").is_dir():
        return root / "training"
    return root


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image: from the PNG header when possible, else by decoding."""
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: cannot read the image")
    return image.shape[1], image.shape[0]


def load_frames(root: str | os.PathLike) -> list[Frame]:
    """Reads a KITTI object layout directory (labels and calibration; images are lazy)."""
    root = _resolve_root(Path(root))
    image_dir = root / "image_2"
    if not image_dir.is_dir():
        raise DatasetError(f"{root}: no image_2/ directory (expected the KITTI object layout)")
    images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise DatasetError(f"{image_dir}: no images")
    frames = []
    for path in images:
        frame_id = path.stem
        label_path, calib_path = (
            root / "label_2" / f"{frame_id}.txt",
            root / "calib" / f"{frame_id}.txt",
        )
        for needed in (label_path, calib_path):
            if not needed.is_file():
                raise DatasetError(f"{needed}: missing (image {path.name} has no such file)")
        try:
            labels = tuple(read_object_labels(label_path))
            P = read_projection(calib_path, "P2")
        except KittiFormatError as exc:
            raise DatasetError(str(exc)) from exc
        width, height = _image_size(path)
        frames.append(Frame(frame_id, path, Camera(P, width, height), labels))
    return frames


def mirror_camera(camera: Camera) -> Camera:
    """The camera of the horizontally flipped image: ``M P F`` (u → W − u, world x → −x)."""
    M = np.array([[-1.0, 0, camera.width], [0, 1, 0], [0, 0, 1]])
    F = np.diag([-1.0, 1, 1, 1])
    return Camera(M @ camera.P @ F, camera.width, camera.height)


def mirror_labels(labels: Sequence[Detection], width: int) -> list[Detection]:
    """Labels of the horizontally flipped image (and mirrored world) of a ``width``-wide image."""
    out = []
    for d in labels:
        x1, y1, x2, y2 = d.bbox
        out.append(
            d.with_(
                bbox=(width - x2, y1, width - x1, y2),
                location=(-d.location[0], d.location[1], d.location[2]),
                rotation_y=float(wrap_angle(math.pi - d.rotation_y)),
                alpha=float(wrap_angle(math.pi - d.alpha)) if heading_known(d.alpha) else d.alpha,
            )
        )
    return out


def _photometric(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, per-channel gain, saturation and noise jitter on uint8 BGR.

    With x the pixel, g its grey level (channel mean), m the image mean, saturation s,
    contrast c, exposure e and white-balance gain w_ch, the jitter is
    ``w_ch e (c (g + s (x − g) − m) + m)`` — linear in (b, g, r), so one 3×4 colour
    transform (cv2.transform, saturating) does it in a single pass; then optional Gaussian
    noise. The grey-level mean equals the image mean, so m is taken before the transform.
    """
    s = rng.uniform(0.6, 1.4)  # saturation
    c = rng.uniform(0.7, 1.3)  # contrast
    gain = rng.uniform(0.65, 1.35) * rng.uniform(0.9, 1.1, size=3)  # exposure, white balance
    m = float(np.mean(cv2.mean(image)[:3]))
    # x' = gain (c s x + c (1 − s) g + (1 − c) m) with g = (b + g + r) / 3.
    matrix = np.full((3, 3), c * (1.0 - s) / 3.0) + np.eye(3) * c * s
    transform = np.concatenate([matrix, np.full((3, 1), (1.0 - c) * m)], axis=1)
    out = cv2.transform(image, (gain[:, None] * transform).astype(np.float32))
    if rng.uniform() < 0.5:
        sigma = rng.uniform(1.0, 6.0)
        noise = _unit_noise(image.size, rng).reshape(image.shape)
        out = cv2.addWeighted(out, 1.0, noise, sigma, 0.0, dtype=cv2.CV_8U)
    return out


_NOISE_BANK: list[np.ndarray] = []


def _unit_noise(size: int, rng: np.random.Generator) -> np.ndarray:
    """``size`` standard-normal float32 values: a slice at a random offset of a fixed bank.

    Drawing fresh noise for every image cost more than the rest of the augmentation; a window
    into a bank four times the image's size is as good a jitter and costs no draw. The bank is
    the same in every process (seed 0), so samples stay a function of their seed.
    """
    need = 4 * size
    if not _NOISE_BANK or _NOISE_BANK[0].size < need:
        bank = np.random.default_rng(0).standard_normal(max(need, 1 << 21), dtype=np.float32)
        _NOISE_BANK[:] = [bank]
    bank = _NOISE_BANK[0]
    start = int(rng.integers(0, bank.size - size + 1))
    return bank[start : start + size]


def _to_uint8_tensor(image_bgr: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 BGR → (3, H, W) uint8 RGB, a view of an (H, W, 3) buffer.

    Training batches stay uint8 until the network (:class:`trainer.model.Detector` scales
    them): a quarter of the bytes through the loader's shared memory, no float pass in the
    worker, and the stacked batch is already channels-last (see :func:`collate`).
    """
    rgb = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(rgb).permute(2, 0, 1)


class KittiObjectDataset(Dataset):
    """One KITTI object layout directory, for training (augmented) or evaluation.

    Args:
        root: the directory.
        spec: the model's spec (input size, coder).
        config: augmentation and assignment settings.
        train: augment and return targets; else return the deployment preprocessing and the
            frame's metadata (see :func:`collate_eval`).
        frames: only these frame ids (default: all).
        complete: every car is labelled; False (self-training labels, which miss the cars the
            detector missed) makes its samples' ``targets["negatives"]`` False: no background
            loss from them (see :mod:`trainer.losses`). A collection of frame ids (file stems,
            as :attr:`Frame.frame_id`) instead: only those frames' labels are complete (for
            example the frames a person reviewed); the others' samples are as for False.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        spec: ModelSpec,
        config: DataConfig | None = None,
        train: bool = True,
        frames: Sequence[str] | None = None,
        complete: bool | Collection[str] = True,
    ):
        self.root = Path(root)
        self.spec = spec
        self.config = config or DataConfig()
        self.train = train
        all_frames = load_frames(self.root)
        if frames is not None:
            wanted = set(frames)
            all_frames = [f for f in all_frames if f.frame_id in wanted]
        self.frames = all_frames
        if isinstance(complete, str):
            raise TypeError("complete: expected a bool or a collection of frame ids, got a str")
        self.complete = complete
        self._complete_ids = None if isinstance(complete, bool) else frozenset(complete)
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def _read(self, index: int) -> np.ndarray:
        frame = self.frames[index]
        image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{frame.image_path}: cannot read the image")
        if image.shape[:2] != (frame.camera.height, frame.camera.width):
            raise DatasetError(
                f"{frame.image_path}: size {image.shape[1]}×{image.shape[0]} differs from the "
                f"dataset's {frame.camera.width}×{frame.camera.height}"
            )
        return image

    def _letterboxed(self, index: int) -> np.ndarray:
        if index in self._cache:
            return self._cache[index]
        frame = self.frames[index]
        box = Letterbox.fit(frame.camera.width, frame.camera.height, self.spec)
        canvas = letterbox_uint8(self._read(index), box, self.spec)
        if self.config.cache_images:
            self._cache[index] = canvas
        return canvas

    def __getitem__(self, item: int | tuple[int, int]) -> dict:
        index, seed = item if isinstance(item, tuple) else (item, index_seed(item))
        if not self.train:
            return self._eval_item(index)
        return self.training_sample(index, np.random.default_rng(seed))

    def _eval_item(self, index: int) -> dict:
        frame = self.frames[index]
        x, box = preprocess(self._read(index), self.spec)
        return {"image": torch.from_numpy(x[0]), "letterbox": box, "frame": frame}

    def training_sample(self, index: int, rng: np.random.Generator) -> dict:
        """An augmented image with its dense targets and ground-truth boxes (network pixels)."""
        frame, cfg, spec = self.frames[index], self.config, self.spec
        image = self._letterboxed(index)
        camera, labels = frame.camera, list(frame.labels)
        box = Letterbox.fit(camera.width, camera.height, spec)
        s = box.scale
        affine = np.array([[s, 0.0, box.pad_x], [0.0, s, box.pad_y], [0.0, 0.0, 1.0]])
        flip = rng.uniform() < cfg.flip_prob
        if flip:
            labels = mirror_labels(labels, camera.width)
            camera = mirror_camera(camera)
            affine[0, 2] = spec.input_width - box.pad_x - s * frame.camera.width
        if cfg.scale_jitter > 0:
            zoom = rng.uniform(1.0 - cfg.scale_jitter, 1.0 + cfg.scale_jitter)
            cu = rng.uniform(0.0, spec.input_width)
            cv = rng.uniform(0.3, 0.7) * spec.input_height
            jitter = np.array(
                [[zoom, 0.0, (1 - zoom) * cu], [0.0, zoom, (1 - zoom) * cv], [0, 0, 1]]
            )
            warp = jitter
            if flip:  # flip and zoom in one warp (continuous coordinates: u → W − u)
                warp = jitter @ np.array([[-1.0, 0.0, spec.input_width], [0, 1, 0], [0, 0, 1]])
            pixel = warp[:2].copy()
            pixel[:, 2] += 0.5 * (pixel[:, :2].sum(axis=1) - 1.0)  # → OpenCV pixel indices
            fill = (round(spec.pad_value * 255),) * 3
            image = cv2.warpAffine(
                image,
                pixel,
                (spec.input_width, spec.input_height),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=fill,
            )
            affine = jitter @ affine
        elif flip:
            image = cv2.flip(image, 1)
        if cfg.photometric:
            image = _photometric(image, rng)
        objects = labels_to_objects(labels, camera, affine, spec)
        objects["box"] = _clip_boxes(objects["box"], spec)
        targets = encode(objects, spec, min_height=cfg.min_height, min_depth=cfg.min_depth)
        ids = self._complete_ids
        targets["negatives"] = torch.tensor(self.complete if ids is None else frame.frame_id in ids)
        others = [d for d in labels if d.type in IGNORE_TYPES]
        other_boxes = np.array([d.bbox for d in others], dtype=np.float64).reshape(-1, 2, 2)
        other_boxes = other_boxes @ affine[:2, :2].T + affine[:2, 2]
        other_boxes = np.concatenate([other_boxes.min(1), other_boxes.max(1)], axis=1)
        gt_boxes = np.concatenate([objects["box"], _clip_boxes(other_boxes, spec)], axis=0)
        return {
            "image": _to_uint8_tensor(image),
            "targets": targets,
            "gt_boxes": gt_boxes,
        }


def _clip_boxes(boxes: np.ndarray, spec: ModelSpec) -> np.ndarray:
    boxes = boxes.copy()
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, spec.input_width)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, spec.input_height)
    return boxes


def index_seed(index: int) -> int:
    return int(np.random.SeedSequence([index]).generate_state(1)[0])


def collate(samples: list[dict]) -> dict:
    """Training batch: uint8 images (B, 3, H, W) in channels-last memory, dense targets
    (B, …), padded ``gt_boxes``."""
    images = torch.stack([s["image"].permute(1, 2, 0) for s in samples]).permute(0, 3, 1, 2)
    targets = {k: torch.stack([s["targets"][k] for s in samples]) for k in samples[0]["targets"]}
    m = max((len(s["gt_boxes"]) for s in samples), default=0)
    gt = torch.zeros(len(samples), m, 4)
    valid = torch.zeros(len(samples), m, dtype=torch.bool)
    for b, s in enumerate(samples):
        n = len(s["gt_boxes"])
        gt[b, :n] = torch.as_tensor(s["gt_boxes"], dtype=torch.float32)
        valid[b, :n] = True
    targets["gt_boxes"], targets["gt_valid"] = gt, valid
    return {"image": images, "targets": targets}


def collate_eval(samples: list[dict]) -> dict:
    """Evaluation batch: images (B, 3, H, W), and per-image ``letterbox`` and ``frame`` lists."""
    return {
        "image": torch.stack([s["image"] for s in samples]),
        "letterbox": [s["letterbox"] for s in samples],
        "frame": [s["frame"] for s in samples],
    }


class MixedDataset(Dataset):
    """Several datasets behind one index; items are (global index, augmentation seed)."""

    def __init__(self, datasets: Sequence[KittiObjectDataset]):
        if not datasets:
            raise ValueError("datasets: expected at least one")
        self.datasets = list(datasets)
        self.offsets = np.cumsum([0] + [len(d) for d in self.datasets])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, item: tuple[int, int]) -> dict:
        index, seed = item
        d = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return self.datasets[d][(index - int(self.offsets[d]), seed)]


class MixedSampler(Sampler):
    """Draws an epoch from several datasets in proportion to their weights.

    Each dataset contributes ``round(num_samples · w_d / Σw)`` items, taken from its own
    shuffled order (cycling when it is drawn more often than it is large), then everything is
    shuffled. Yields (global index, augmentation seed); deterministic given seed and epoch.
    """

    def __init__(
        self, sizes: Sequence[int], weights: Sequence[float], num_samples: int | None, seed: int
    ):
        if len(sizes) != len(weights):
            raise ValueError(
                f"weights: expected {len(sizes)} (one per dataset), got {len(weights)}"
            )
        if any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError(
                f"weights: expected non-negative weights with a positive sum, got {weights}"
            )
        self.sizes, self.weights = list(sizes), [float(w) for w in weights]
        self.num_samples = int(num_samples if num_samples is not None else sum(sizes))
        self.seed, self.epoch = seed, 0
        self.offsets = np.cumsum([0, *self.sizes])

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return sum(self._counts())

    def _counts(self) -> list[int]:
        total = sum(self.weights)
        return [round(self.num_samples * w / total) for w in self.weights]

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        picks = []
        for d, count in enumerate(self._counts()):
            if count == 0 or self.sizes[d] == 0:
                continue
            reps = -(-count // self.sizes[d])
            order = np.concatenate([rng.permutation(self.sizes[d]) for _ in range(reps)])[:count]
            picks.append(order + self.offsets[d])
        indices = rng.permutation(np.concatenate(picks)) if picks else np.zeros(0, dtype=np.int64)
        seeds = rng.integers(0, 2**31 - 1, size=len(indices))
        return iter([(int(i), int(s)) for i, s in zip(indices, seeds, strict=True)])


def kmeans_anchors(
    datasets: Sequence[KittiObjectDataset], k: int, iterations: int = 50
) -> tuple[float, ...]:
    """K anchor depths by 1-D k-means in log depth over the training cars' normalised depths."""
    z = []
    for ds in datasets:
        for frame in ds.frames:
            box = Letterbox.fit(frame.camera.width, frame.camera.height, ds.spec)
            affine = np.array([[box.scale, 0, box.pad_x], [0, box.scale, box.pad_y], [0, 0, 1.0]])
            objects = labels_to_objects(list(frame.labels), frame.camera, affine, ds.spec)
            z.append(objects["z_norm"][objects["z_norm"] > ds.config.min_depth])
    values = np.log(np.concatenate(z)) if z else np.zeros(0)
    if values.size < k:
        raise DatasetError(f"need at least {k} cars to place {k} anchors, found {values.size}")
    centers = np.quantile(values, (np.arange(k) + 0.5) / k)
    for _ in range(iterations):
        assign = np.abs(values[:, None] - centers[None]).argmin(axis=1)
        for c in range(k):
            if np.any(assign == c):
                centers[c] = values[assign == c].mean()
    return tuple(float(x) for x in np.round(np.sort(np.exp(centers)), 3))


def data_fingerprint(roots: Sequence[str | os.PathLike]) -> str:
    """SHA-256 over each dataset's ``manifest.json`` (if any) and its file names and sizes."""
    digest = hashlib.sha256()
    for root in roots:
        root = Path(root)
        manifest = root / "manifest.json"
        if manifest.is_file():
            digest.update(manifest.read_bytes())
        base = _resolve_root(root)
        for sub in ("image_2", "label_2", "calib"):
            directory = base / sub
            if directory.is_dir():
                for path in sorted(directory.iterdir()):
                    digest.update(f"{sub}/{path.name}:{path.stat().st_size}\n".encode())
    return digest.hexdigest()
