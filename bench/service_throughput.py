"""Labeling-service throughput: frames/s and p50/p95 latency through HTTP at 1 and 4
concurrent sessions, next to the raw onnxruntime rate on the same images, in the same run.

    .venv/bin/python bench/service_throughput.py                     # default model
    .venv/bin/python bench/service_throughput.py --model runs/tiny/model.onnx --frames 80

The model is ``--model``, else the shipped ``service/assets/model.onnx``, else an untrained
``tiny`` export (same architecture and cost as a trained one). Images are a rendered synthetic
drive (``trainer.synth``) at KITTI's 1242×375, sent as JPEG (quality 90) with their poses.

What is compared:
* raw: ``InferenceSession.run`` alone on the preprocessed images, back to back, same threads;
* HTTP: the full service — upload, JPEG decode, letterbox, onnxruntime, decoding + NMS,
  landmark-map update, SQLite commit (fsync) and the JSON answer — uvicorn in a subprocess.
Target: HTTP frames/s ≥ 0.85 × raw. Run on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapping.decoding import ModelSpec, decode, preprocess  # noqa: E402
from mapping.geometry import Camera  # noqa: E402
from mapping.kitti import read_poses, read_projection  # noqa: E402
from service.config import DEFAULT_MODEL_PATH  # noqa: E402

KEY = "bench-key"


def _model(path: str | None, tmp: Path) -> Path:
    if path:
        return Path(path)
    if DEFAULT_MODEL_PATH.exists():
        return DEFAULT_MODEL_PATH
    from trainer.export import export_untrained

    out = tmp / "untrained_tiny.onnx"
    export_untrained("tiny", out)
    print(f"(no shipped model: using an untrained 'tiny' export, {out})", file=sys.stderr)
    return out


def _frames(tmp: Path, n: int) -> tuple[np.ndarray, int, int, list[bytes], np.ndarray]:
    from trainer.synth.writers import write_sequences

    out = tmp / "synth"
    write_sequences(out, "target", count=1, frames=n, seed=0)
    seq = out / "sequences" / "00"
    P = read_projection(seq / "calib.txt", "P2")
    poses = read_poses(out / "poses" / "00.txt")
    jpegs = []
    for path in sorted((seq / "image_2").glob("*.png")):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        jpegs.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    height, width = cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_COLOR).shape[:2]
    return P, width, height, jpegs, poses


def _raw_rates(
    model: Path, jpegs: list[bytes], camera, threads: int, n: int
) -> tuple[float, float]:
    """(session.run alone, preprocess + run + decode) frames/s, on already decoded images."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    spec = ModelSpec.from_metadata(session.get_modelmeta().custom_metadata_map)
    images = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs]
    inputs = [preprocess(image, spec)[0] for image in images]
    for x in inputs[:3]:
        session.run([spec.output_name], {spec.input_name: x})
    start = time.perf_counter()
    for k in range(n):
        session.run([spec.output_name], {spec.input_name: inputs[k % len(inputs)]})
    run_only = n / (time.perf_counter() - start)
    start = time.perf_counter()
    for k in range(n):
        x, box = preprocess(images[k % len(images)], spec)
        raw = session.run([spec.output_name], {spec.input_name: x})[0]
        decode(raw[0], spec, camera, box, 0.3, 0.5)
    return run_only, n / (time.perf_counter() - start)


class _Server:
    def __init__(self, model: Path, data: Path, threads: int, slots: int, fsync: bool):
        with __import__("socket").socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        env = dict(os.environ)
        env.update(
            SELFSUP3D_DATA_DIR=str(data),
            SELFSUP3D_MODEL_PATH=str(model),
            SELFSUP3D_API_KEYS=f"{KEY}:bench",
            SELFSUP3D_INTRA_OP_THREADS=str(threads),
            SELFSUP3D_INFERENCE_SLOTS=str(slots),
            SELFSUP3D_FSYNC=str(fsync).lower(),
        )
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "service.main:create_app", "--factory",
             "--port", str(self.port), "--log-level", "warning", "--no-access-log"],
            cwd=ROOT, env=env,
        )  # fmt: skip
        self.url = f"http://127.0.0.1:{self.port}"
        for _ in range(300):
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError("service did not become ready")

    def stages(self) -> dict[str, float]:
        """Mean seconds per frame of each stage, from the service's own histograms."""
        text = httpx.get(self.url + "/metrics", headers={"Authorization": f"Bearer {KEY}"}).text
        sums, counts = {}, {}
        for line in text.splitlines():
            for kind, table in (("_sum", sums), ("_count", counts)):
                head = f'selfsup3d_frame_stage_seconds{kind}{{stage="'
                if line.startswith(head):
                    stage, value = line[len(head) :].split('"} ')
                    table[stage] = float(value)
        return {k: sums[k] / counts[k] for k in sums if counts.get(k)}

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)


def _http_run(url: str, camera: dict, jpegs, poses, sessions: int, per_session: int):
    headers = {"Authorization": f"Bearer {KEY}"}
    latencies: list[float] = []
    lock = threading.Lock()
    with httpx.Client(base_url=url, headers=headers) as c:
        ids = [
            c.post("/v1/sessions", json={"camera": camera}).json()["id"] for _ in range(sessions)
        ]
        for sid in ids:  # warm-up frame per session (not timed)
            _post(c, sid, 10**6, poses[0], jpegs[0])

    def stream(sid: str, offset: int) -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=60) as c:
            for k in range(per_session):
                i = (k + offset) % len(jpegs)
                t0 = time.perf_counter()
                _post(c, sid, k, poses[i], jpegs[i])
                with lock:
                    latencies.append(time.perf_counter() - t0)

    threads = [threading.Thread(target=stream, args=(sid, 7 * n)) for n, sid in enumerate(ids)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    ms = np.array(latencies) * 1e3
    return len(latencies) / wall, float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def _post(c: httpx.Client, sid: str, index: int, T: np.ndarray, jpeg: bytes) -> None:
    meta = {"index": index, "T_world_cam": T.ravel().tolist()}
    r = c.post(
        f"/v1/sessions/{sid}/frames",
        data={"meta": json.dumps(meta)},
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
    )
    r.raise_for_status()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="ONNX model (default: the shipped one, else untrained tiny)")
    p.add_argument("--frames", type=int, default=60, help="frames per measurement and session")
    p.add_argument("--images", type=int, default=20, help="distinct rendered images (cycled)")
    p.add_argument("--sessions", default="1,4", help="concurrent sessions to measure")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads")
    p.add_argument("--slots", type=int, default=1, help="SELFSUP3D_INFERENCE_SLOTS")
    p.add_argument("--no-fsync", action="store_true", help="SELFSUP3D_FSYNC=false")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        model = _model(args.model, tmp)
        P, width, height, jpegs, poses = _frames(tmp, args.images)
        camera = {"P": P.ravel().tolist(), "width": width, "height": height}
        rows = []
        server = _Server(model, tmp / "store", args.threads, args.slots, not args.no_fsync)
        try:
            cam = Camera(P, width, height)
            for n in (int(s) for s in args.sessions.split(",")):
                # raw rates right before and after the HTTP run (the machine may be shared)
                before = _raw_rates(model, jpegs, cam, args.threads, args.frames)
                fps, p50, p95 = _http_run(server.url, camera, jpegs, poses, n, args.frames)
                after = _raw_rates(model, jpegs, cam, args.threads, args.frames)
                raw, pipeline = (before[0] + after[0]) / 2, (before[1] + after[1]) / 2
                rows.append({"sessions": n, "raw_fps": raw, "pipeline_fps": pipeline,
                             "http_fps": fps, "p50_ms": p50, "p95_ms": p95,
                             "ratio": fps / raw, "ratio_pipeline": fps / pipeline})  # fmt: skip
            stages = server.stages()
        finally:
            server.stop()
    print(f"model {model.name}, images {width}×{height} JPEG, {args.frames} frames/session, "
          f"intra-op threads {args.threads or 'default'}, inference slots {args.slots}, "
          f"fsync {'off' if args.no_fsync else 'on'}, "
          f"{os.cpu_count()} CPUs\n")  # fmt: skip
    print("| sessions | raw run frames/s | raw pre+run+decode frames/s | HTTP frames/s "
          "| HTTP / raw run | HTTP / raw pipeline | p50 ms | p95 ms |")  # fmt: skip
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['sessions']} | {r['raw_fps']:.1f} | {r['pipeline_fps']:.1f} | "
              f"{r['http_fps']:.1f} | {r['ratio']:.2f} | {r['ratio_pipeline']:.2f} | "
              f"{r['p50_ms']:.1f} | {r['p95_ms']:.1f} |")  # fmt: skip
    print("\nservice-side mean per frame (all runs): " + ", ".join(
        f"{k} {v * 1e3:.1f} ms" for k, v in stages.items()))  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
