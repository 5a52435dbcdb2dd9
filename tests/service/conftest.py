"""Fixtures of the service tests: an untrained ONNX model, synthetic streams, a live server.

The live server is the real thing: ``uvicorn`` in a subprocess on a free loopback port, a real
SQLite file under ``tmp_path`` (or a PostgreSQL database: ``database_url=...``), real
onnxruntime, real HTTP through httpx. ``database_url`` runs a store test on both engines.
"""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import tarfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import make_transform
from tests.service.databases import ENGINES, database

ROOT = Path(__file__).resolve().parents[2]
KEYS = "key-a:tenant-a,key-b:tenant-b"
AUTH_A = {"Authorization": "Bearer key-a"}
AUTH_B = {"Authorization": "Bearer key-b"}
WIDTH, HEIGHT = 320, 96
K = [150.0, 0.0, 160.0, 0.0, 150.0, 48.0, 0.0, 0.0, 1.0]
CAMERA_JSON = {"K": K, "width": WIDTH, "height": HEIGHT}


@pytest.fixture(scope="session")
def camera() -> Camera:
    return Camera.from_K(np.array(K), WIDTH, HEIGHT)


def export_model(path: Path, seed: int = 0) -> Path:
    """An untrained 'tiny' detector with a small input (tests may use torch to MAKE it)."""
    from trainer.export import export_untrained

    export_untrained("tiny", path, seed=seed, input_width=WIDTH, input_height=HEIGHT)
    return path


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("models")
    export_model(out / "model.onnx", seed=0)
    export_model(out / "model_v2.onnx", seed=1)
    return out


@pytest.fixture(scope="session")
def model_path(model_dir) -> Path:
    return model_dir / "model.onnx"


def image_bytes(rng: np.random.Generator, ext: str = ".png", size=(WIDTH, HEIGHT)) -> bytes:
    """A random textured image encoded by OpenCV."""
    small = rng.integers(0, 255, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
    image = cv2.resize(small, size, interpolation=cv2.INTER_LINEAR)
    ok, data = cv2.imencode(ext, image)
    assert ok
    return data.tobytes()


def drive_log_tar(members: dict[str, bytes], folder: str = "seq") -> bytes:
    """A drive log's archive: ``members`` (``calib.txt``, ``image_2/000000.png``, …) under one
    ``folder``, as an uploader packs it."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(f"{folder}/{name}")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def pose_forward(z: float) -> np.ndarray:
    """Camera at (0, 0, z) looking down +z (world = first camera frame)."""
    return make_transform(np.eye(3), np.array([0.0, 0.0, z]))


@dataclass
class SyntheticStream:
    """A camera driving past static cars; detections are the projected ground truth."""

    camera: Camera
    poses: list[np.ndarray] = field(default_factory=list)
    detections: list[list[Detection]] = field(default_factory=list)


def synthetic_stream(camera: Camera, n_frames: int, seed: int = 0, step: float = 1.0):
    rng = np.random.default_rng(seed)
    n_cars = max(4, n_frames // 8)
    cars_z = rng.uniform(8.0, n_frames * step + 40.0, n_cars)
    cars_x = rng.choice([-4.0, 4.0], n_cars) + rng.uniform(-0.5, 0.5, n_cars)
    cars_yaw = rng.choice([0.0, np.pi / 2, -np.pi / 2], n_cars) + rng.normal(0, 0.05, n_cars)
    stream = SyntheticStream(camera)
    dims = np.array([1.5, 1.6, 3.9])
    for k in range(n_frames):
        T_world_cam = pose_forward(k * step)
        loc_cam = np.stack([cars_x, np.full(n_cars, 1.6), cars_z - k * step], axis=1)
        keep = (loc_cam[:, 2] > 4.0) & (loc_cam[:, 2] < 45.0)
        dets = []
        if keep.any():
            corners = box_corners(np.tile(dims, (keep.sum(), 1)), loc_cam[keep], cars_yaw[keep])
            boxes, valid = project_boxes(camera, corners)
            for loc, yaw, box, ok in zip(loc_cam[keep], cars_yaw[keep], boxes, valid, strict=True):
                if not ok or (box[2] - box[0]) < 4:
                    continue
                alpha = float(yaw - np.arctan2(loc[0], loc[2]))
                dets.append(
                    Detection(
                        alpha=alpha,
                        bbox=tuple(float(v) for v in box),
                        dims=tuple(dims),
                        location=tuple(float(v) for v in loc),
                        rotation_y=float(yaw),
                        score=0.9,
                    )
                )
        stream.poses.append(T_world_cam)
        stream.detections.append(dets)
    return stream


def det_json(det: Detection) -> dict:
    keys = ("type", "alpha", "bbox", "dims", "location", "rotation_y", "score")
    return {k: v for k, v in det.as_dict().items() if k in keys}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``uvicorn service.main:create_app`` in a subprocess; settings through the environment."""

    def __init__(
        self,
        data_dir: Path,
        model: Path | None,
        port: int | None = None,
        log: Path | None = None,
        **env,
    ):
        self.data_dir, self.model, self.log = data_dir, model, log
        self.port = port or free_port()
        self.env = {k.upper(): str(v) for k, v in env.items()}
        self.proc: subprocess.Popen | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> ServerProcess:
        env = dict(os.environ)
        env.update(
            SELFSUP3D_DATA_DIR=str(self.data_dir),
            SELFSUP3D_API_KEYS=KEYS,
            SELFSUP3D_LOG_LEVEL="warning",
            OMP_NUM_THREADS="1",
        )
        level = env["SELFSUP3D_LOG_LEVEL"] if "LOG_LEVEL" not in self.env else self.env["LOG_LEVEL"]
        output = open(self.log, "ab") if self.log else None
        if self.model is not None:
            env["SELFSUP3D_MODEL_PATH"] = str(self.model)
        env.update({f"SELFSUP3D_{k}": v for k, v in self.env.items()})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "service.main:create_app", "--factory",
             "--host", "127.0.0.1", "--port", str(self.port), "--log-level", level.lower()],
            cwd=ROOT,
            env=env,
            stdout=output,
            stderr=subprocess.STDOUT if output else None,
        )  # fmt: skip
        if output:
            output.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise TimeoutError("server did not start")

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


@pytest.fixture(scope="module")
def server(tmp_path_factory, model_path) -> Iterator[ServerProcess]:
    """One live server per test module (its own store)."""
    proc = ServerProcess(tmp_path_factory.mktemp("store"), model_path).start()
    yield proc
    proc.stop()


@pytest.fixture
def client_a(server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers=AUTH_A, timeout=30.0) as c:
        yield c


@pytest.fixture
def client_b(server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers=AUTH_B, timeout=30.0) as c:
        yield c


@pytest.fixture(params=ENGINES)
def database_url(request) -> Iterator[str | None]:
    """Each store test on both engines: None (SQLite under the data directory) or the URL of
    a fresh PostgreSQL database (see :mod:`tests.service.databases`)."""
    with database(request.param) as url:
        yield url
