"""The inference letterbox against the training one: accuracy and cost, in one run.

    .venv/bin/python bench/letterbox_accuracy.py                  # seeds 5 and 6, 3 × 80 frames
    .venv/bin/python bench/letterbox_accuracy.py --seeds 7 --model runs/x/model.onnx

:func:`mapping.decoding.preprocess` letterboxes with :func:`~mapping.decoding.letterbox_warped`
(an integer-factor area shrink, then one bilinear warp); the training cache uses
:func:`~mapping.decoding.letterbox_uint8` (one area resize by the exact factor). Both are
evaluated with :func:`mapping.metrics.evaluate` (moderate cars, IoU 0.5) on synthetic target
drives rendered from seeds that neither the shipped model nor any tuning saw, each frame sent
through a JPEG (quality 90) as a client would; the cost is CPU ms per letterbox on the same
images.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapping.decoding import (  # noqa: E402
    Letterbox,
    decode,
    letterbox_uint8,
    letterbox_warped,
)
from mapping.geometry import Camera  # noqa: E402
from mapping.kitti import read_object_labels, read_projection  # noqa: E402
from mapping.metrics import evaluate  # noqa: E402
from service.config import DEFAULT_MODEL_PATH  # noqa: E402
from service.inference import Detector  # noqa: E402

METHODS = {
    "letterbox_uint8 (training)": letterbox_uint8,
    "letterbox_warped (inference)": letterbox_warped,
}


def _drives(out: Path, seed: int, count: int, frames: int):
    """[(camera, [(jpeg bytes, ground truth)])] of rendered target drives."""
    from trainer.synth.writers import write_sequences

    write_sequences(out, "target", count=count, frames=frames, seed=seed)
    drives = []
    for seq in sorted((out / "sequences").iterdir()):
        P = read_projection(seq / "calib.txt", "P2")
        items = []
        for path in sorted((seq / "image_2").glob("*.png")):
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
            gt = read_object_labels(
                out / "ground_truth" / seq.name / "label_2" / f"{path.stem}.txt"
            )
            items.append((jpeg, gt))
        height, width = image.shape[:2]
        drives.append((Camera(P, width, height), items))
    return drives


def _detect(detector: Detector, letterbox, image: np.ndarray, camera: Camera, threshold: float):
    spec = detector.spec
    box = Letterbox.fit(camera.width, camera.height, spec)
    canvas = letterbox(image, box, spec)
    x = cv2.dnn.blobFromImage(canvas, 1.0 / 255.0, swapRB=True)
    return decode(detector.run(x)[0], spec, camera, box, threshold, 0.5)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="ONNX model (default: the shipped one)")
    p.add_argument("--seeds", default="5,6", help="render seeds, comma-separated")
    p.add_argument("--drives", type=int, default=3, help="drives per seed")
    p.add_argument("--frames", type=int, default=80, help="frames per drive")
    p.add_argument("--threshold", type=float, default=0.05, help="score threshold (AP)")
    args = p.parse_args()
    model = Path(args.model) if args.model else DEFAULT_MODEL_PATH
    if not model.is_file():
        p.error(f"--model: no such file: {model}")
    detector = Detector(str(model), "bench")
    print(f"model {model.name}, {args.drives} drives × {args.frames} frames per seed, JPEG q90\n")
    print("| seed | letterbox | AP | recall | precision | AbsRel | MedErr (°) | CPU ms |")
    print("| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for seed in (int(s) for s in args.seeds.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            drives = _drives(Path(tmp), seed, args.drives, args.frames)
        for name, letterbox in METHODS.items():
            pairs, cpu, n = [], 0.0, 0
            for camera, items in drives:
                box = Letterbox.fit(camera.width, camera.height, detector.spec)
                for jpeg, gt in items:
                    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                    start = time.process_time()
                    letterbox(image, box, detector.spec)
                    cpu += time.process_time() - start
                    n += 1
                    pairs.append((_detect(detector, letterbox, image, camera, args.threshold), gt))
            e = evaluate(pairs)
            print(f"| {seed} | {name} | {e.ap:.3f} | {e.recall:.3f} | {e.precision:.3f} | "
                  f"{e.depth['abs_rel']:.3f} | {e.viewpoint['med_err_deg']:.1f} | "
                  f"{cpu / n * 1e3:.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
