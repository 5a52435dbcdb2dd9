"""The onnxruntime wrapper: one loaded model, its :class:`~mapping.contracts.model_spec.ModelSpec`, and a
``detect`` that goes from a BGR image to KITTI-frame detections.

Pre- and post-processing are :func:`mapping.contracts.decoding.preprocess` / :func:`mapping.contracts.decoding.decode`
(the ONNX contract shared with the trainer); this module only runs the network.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np
import onnxruntime as ort

from mapping.contracts.decoding import decode, preprocess
from mapping.contracts.detections import Detection
from mapping.contracts.model_spec import ModelSpec
from mapping.geometry.camera import Camera

__all__ = ["Detector", "ModelInvalid"]


class ModelInvalid(ValueError):
    """The bytes are not a model this service can run (the message says why)."""


class Detector:
    """A loaded ONNX detector. Thread-safe: onnxruntime sessions allow concurrent ``run``.

    Args:
        model: path to an ``.onnx`` file or its bytes.
        version: the registry version string recorded with every detection it makes.
        intra_op_threads: onnxruntime intra-op threads (0 = its default).
        slots: a semaphore bounding concurrent runs (shared by the registry), or None.
        on_wait: called with +1 / -1 when a run starts / stops waiting for a slot.

    Raises:
        ModelInvalid: unloadable model, metadata the decoder cannot read, or a self-test run
            (one blank image) that fails or gives non-finite outputs.
    """

    def __init__(
        self,
        model: str | bytes,
        version: str,
        intra_op_threads: int = 0,
        slots: threading.Semaphore | None = None,
        on_wait: Callable[[int], None] | None = None,
    ):
        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_op_threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        # No busy-waiting between runs: onnxruntime's pool threads otherwise spin for a while
        # after each run, on the cores that the map update, SQLite and HTTP of the other
        # frames need (measured: bench/service_throughput.py).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises several unrelated exception types
            raise ModelInvalid(f"onnxruntime cannot load the model: {exc}") from None
        metadata = self.session.get_modelmeta().custom_metadata_map
        try:
            self.spec = ModelSpec.from_metadata(metadata)
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelInvalid(f"model metadata: {exc}") from None
        inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if self.spec.input_name not in inputs or self.spec.output_name not in outputs:
            raise ModelInvalid(
                f"model graph has inputs {inputs} / outputs {outputs}, metadata names "
                f"{self.spec.input_name!r} / {self.spec.output_name!r}"
            )
        self.version = version
        self._slots = slots
        self._on_wait = on_wait
        self._self_test()

    def _self_test(self) -> None:
        """Runs the whole frame path once — preprocess, the network, decode with the metadata
        the model declares — on a grey frame of the network's input size, so a model whose
        output does not match its metadata (one anchor too many, a missing channel) is refused
        at upload instead of failing every frame later."""
        spec = self.spec
        image = np.full((spec.input_height, spec.input_width, 3), 128, dtype=np.uint8)
        f = float(max(spec.input_width, spec.input_height))
        camera = Camera.from_K(
            [f, 0.0, spec.input_width / 2, 0.0, f, spec.input_height / 2, 0.0, 0.0, 1.0],
            spec.input_width,
            spec.input_height,
        )
        x, letterbox = preprocess(image, spec)
        try:
            raw = self.run(x)
        except Exception as exc:
            raise ModelInvalid(f"model does not run on a blank input: {exc}") from None
        if not np.all(np.isfinite(raw)):
            raise ModelInvalid("model gives non-finite outputs on a blank input")
        try:
            decode(raw[0], spec, camera, letterbox, 0.0, 0.5)
        except Exception as exc:  # the decoder's checks say what does not match
            raise ModelInvalid(f"model output does not match its metadata: {exc}") from None

    def run(self, x: np.ndarray) -> np.ndarray:
        """Runs the network on a preprocessed batch (N, 3, H, W) float32 → raw output."""
        return self._run(x)[0]

    def _run(self, x: np.ndarray) -> tuple[np.ndarray, float, float]:
        """(raw output, seconds waiting for a slot, seconds in onnxruntime)."""
        feeds = {self.spec.input_name: x}
        if self._slots is None:
            start = time.perf_counter()
            raw = self.session.run([self.spec.output_name], feeds)[0]
            return raw, 0.0, time.perf_counter() - start
        if self._on_wait:
            self._on_wait(+1)
        start = time.perf_counter()
        try:
            self._slots.acquire()
        finally:
            if self._on_wait:
                self._on_wait(-1)
        acquired = time.perf_counter()
        try:
            raw = self.session.run([self.spec.output_name], feeds)[0]
        finally:
            self._slots.release()
        return raw, acquired - start, time.perf_counter() - acquired

    def detect(
        self,
        image_bgr: np.ndarray,
        camera: Camera,
        score_threshold: float,
        nms_iou: float = 0.5,
    ) -> tuple[list[Detection], float, float]:
        """Detections in one image.

        Args:
            image_bgr: (H, W, 3) uint8 BGR image of ``camera``'s size.
            camera: the image's camera (original resolution).
            score_threshold: detections below this score are dropped.
            nms_iou: non-maximum suppression IoU threshold.

        Returns:
            (detections, seconds spent in onnxruntime, seconds waiting for an inference slot
            before that).
        """
        x, letterbox = preprocess(image_bgr, self.spec)
        raw, wait, elapsed = self._run(x)
        detections = decode(raw[0], self.spec, camera, letterbox, score_threshold, nms_iou)
        kept = [d for d in detections if d.is_finite() and math.isfinite(d.score or 0.0)]
        return kept, elapsed, wait
