"""Labeling-service throughput: frames/s and p50/p95 latency through HTTP at 1 and 4
concurrent sessions, next to the raw onnxruntime rate on the same images, in the same run.

    .venv/bin/python bench/service_throughput.py                     # default model, fsync on
    .venv/bin/python bench/service_throughput.py --frames 80 --fsync both --out /tmp/t.json
    .venv/bin/python bench/service_throughput.py --model runs/tiny/model.onnx --sessions 1,2,4

The model is ``--model``, else the shipped ``service/assets/model.onnx``, else an untrained
``tiny`` export (same architecture and cost as a trained one, but it detects little, so the map
has almost nothing to do). Images are a rendered synthetic drive (``trainer.synth``) at KITTI's
1242×375, sent as JPEG (quality 90) with their poses, one multipart POST per frame. By
default there are as many rendered frames as frames sent, so each session is one real drive
in order (``--images`` fewer cycles them: the camera jumps back to the start, the map sees the
same cars again and again, and its cost per frame grows with their observation counts).

What is compared (all on the same images, in this one process and run):

* **raw run** — the raw model rate: ``InferenceSession.run`` alone on already preprocessed
  (1, 3, H, W) inputs, batch 1, back to back, onnxruntime's default options (intra-op threads:
  ``--threads``, 0 = all cores; spinning on). Nothing but the network. THE TARGET IS AGAINST
  THIS: HTTP frames/s ≥ 0.85 × raw run frames/s.
* **raw pipeline** — JPEG decode + letterbox + run + decoding/NMS (``mapping.contracts.decoding``), one
  thread, back to back: what a client doing its own inference would get.
* **HTTP** — the whole service, ``selfsup3d serve`` in a subprocess with default settings
  except those named in the header: multipart upload, JSON meta validation, JPEG decode,
  inference, the landmark-map update (ORB on every detection, association, fusion), the
  frame's labels, the durable commit (blob fsync + SQLite WAL commit with
  ``synchronous=FULL`` when fsync is on) and the JSON answer. ``sessions`` client threads
  each stream their own session, one frame at a time (the next is sent when the previous is
  acknowledged).

The raw rates are measured in chunks right before and right after each HTTP run and the
best chunk is reported (the machine may be shared; the best chunk is the least disturbed, so
the ratio is, if anything, pessimistic). Per-stage times come from the service's own
``selfsup3d_frame_stage_seconds`` histograms, differenced around each HTTP run; CPU ms/frame
are the server process's and this (client) process's CPU time during the HTTP run divided by
the frames sent: on a machine with C cores, HTTP frames/s can at best reach
1000 · C / (server + client CPU ms per frame), whatever the latency.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import httpx
import numpy as np
import onnxruntime as ort
from prometheus_client.parser import text_string_to_metric_families

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapping.contracts.decoding import decode, preprocess  # noqa: E402
from mapping.contracts.kitti import read_poses, read_projection  # noqa: E402
from mapping.contracts.model_spec import ModelSpec  # noqa: E402
from mapping.geometry.camera import Camera  # noqa: E402
from service.config import DEFAULT_MODEL_PATH  # noqa: E402
from trainer.service_process import ServiceProcess  # noqa: E402

TARGET = 0.85
_RAW_IMAGES = 20  # images the raw rates cycle through
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _model(path: str | None, tmp: Path) -> Path:
    if path:
        if not Path(path).is_file():
            raise SystemExit(f"service_throughput: no such model: {path}")
        return Path(path)
    if DEFAULT_MODEL_PATH.exists():
        return DEFAULT_MODEL_PATH
    from trainer.export import export_untrained

    out = tmp / "untrained_tiny.onnx"
    export_untrained("tiny", out)
    print(f"(no shipped model: using an untrained 'tiny' export, {out})", file=sys.stderr)
    return out


def synthetic_frames(tmp: Path, n: int) -> tuple[np.ndarray, int, int, list[bytes], np.ndarray]:
    """(P, width, height, n JPEG frames, their poses) of a rendered synthetic target drive."""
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


class _Raw:
    """The raw rates (see the module docstring), measured in chunks of ``chunk`` frames."""

    def __init__(self, model: Path, jpegs: list[bytes], camera: Camera, threads: int):
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
        self.spec = ModelSpec.from_metadata(self.session.get_modelmeta().custom_metadata_map)
        self.jpegs = jpegs = jpegs[:_RAW_IMAGES]  # (the network's cost is the same for any)
        self.camera = camera
        images = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs]
        self.inputs = [preprocess(image, self.spec)[0] for image in images]
        self.run_chunks: list[float] = []
        self.pipeline_chunks: list[float] = []
        self.run_cpu_ms: list[float] = []
        for x in self.inputs[:5]:
            self._run(x)

    def _run(self, x: np.ndarray) -> np.ndarray:
        return self.session.run([self.spec.output_name], {self.spec.input_name: x})[0]

    def measure(self, chunks: int, chunk: int) -> None:
        spec, camera = self.spec, self.camera
        for _ in range(chunks):
            start, cpu = time.perf_counter(), time.process_time()
            for k in range(chunk):
                self._run(self.inputs[k % len(self.inputs)])
            self.run_chunks.append(chunk / (time.perf_counter() - start))
            self.run_cpu_ms.append((time.process_time() - cpu) / chunk * 1e3)
            start = time.perf_counter()
            for k in range(chunk):
                jpeg = self.jpegs[k % len(self.jpegs)]
                image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                x, box = preprocess(image, spec)
                decode(self._run(x)[0], spec, camera, box, 0.3, 0.5)
            self.pipeline_chunks.append(chunk / (time.perf_counter() - start))

    def reset(self) -> None:
        self.run_chunks, self.pipeline_chunks, self.run_cpu_ms = [], [], []


def proc_cpu_seconds(match: Callable[[int, int, str], bool]) -> float:
    """User + system CPU seconds so far of the processes for which ``match(pid, ppid, name)``
    holds (from /proc; a process that ends meanwhile is skipped)."""
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name = text[text.index("(") + 1 : text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        if match(int(stat.parent.name), int(fields[1]), name):
            total += (int(fields[11]) + int(fields[12])) / _CLK_TCK
    return total


def tree_cpu_seconds(pids: set[int]) -> float:
    """:func:`proc_cpu_seconds` of ``pids`` and their children (uvicorn's workers)."""
    return proc_cpu_seconds(lambda pid, ppid, _: pid in pids or ppid in pids)


class _Server(ServiceProcess):
    """The service as ``selfsup3d serve`` runs it (its defaults except the environment given),
    started, with the bench's readings of its CPU time and its per-stage histograms."""

    def __init__(self, model: Path, data: Path, env_overrides: dict[str, str], workers: int = 1):
        super().__init__(data, model, tenant="bench", env=env_overrides, workers=workers)
        self.start()

    def cpu_seconds(self) -> float:
        """User + system CPU time so far of the server process and its worker processes."""
        return tree_cpu_seconds({self.pid})

    def stage_sums(self) -> dict[str, tuple[float, int]]:
        if self.workers > 1:  # each worker has its own metrics: one /metrics is not all
            return {}
        headers = {"Authorization": f"Bearer {self.api_key}"}
        return parse_stage_sums(httpx.get(self.url + "/metrics", headers=headers).text)


def parse_stage_sums(text: str) -> dict[str, tuple[float, int]]:
    """``{stage: (seconds summed, frames counted)}`` from Prometheus text: the
    ``selfsup3d_frame_stage_seconds`` histogram and the frame POST's HTTP latency (as
    stage ``http``)."""
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    # By sample name: text without "# TYPE" lines parses as one untyped family per sample.
    samples = (s for family in text_string_to_metric_families(text) for s in family.samples)
    for sample in samples:
        base, _, kind = sample.name.rpartition("_")
        if kind not in ("sum", "count"):
            continue
        labels = sample.labels
        if base == "selfsup3d_frame_stage_seconds":
            stage = labels.get("stage")
        elif (
            base == "selfsup3d_http_request_seconds"
            and labels.get("route") == "/v1/sessions/{session_id}/frames"
            and labels.get("method") == "POST"
        ):
            stage = "http"
        else:
            continue
        if kind == "sum":
            sums[stage] = float(sample.value)
        else:
            counts[stage] = int(sample.value)
    return {k: (sums[k], counts.get(k, 0)) for k in sums}


def _stage_means(before, after) -> dict[str, float]:
    """Mean ms per frame of each stage between two :func:`parse_stage_sums` snapshots."""
    out = {}
    for stage, (total, count) in after.items():
        total0, count0 = before.get(stage, (0.0, 0))
        if count > count0:
            out[stage] = (total - total0) / (count - count0) * 1e3
    return out


def _post(c: httpx.Client, sid: str, index: int, T: np.ndarray, jpeg: bytes) -> None:
    meta = {"index": index, "T_world_cam": T.ravel().tolist()}
    r = c.post(
        f"/v1/sessions/{sid}/frames",
        data={"meta": json.dumps(meta)},
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
    )
    r.raise_for_status()


def _http_run(server: _Server, camera: dict, jpegs, poses, sessions: int, per_session: int):
    headers = {"Authorization": f"Bearer {server.api_key}"}
    latencies: list[float] = []
    lock = threading.Lock()
    with httpx.Client(base_url=server.url, headers=headers, timeout=60) as c:
        ids = [
            c.post("/v1/sessions", json={"camera": camera}).json()["id"] for _ in range(sessions)
        ]
        for sid in ids:  # warm-up frame per session (not timed)
            _post(c, sid, 10**6, poses[0], jpegs[0])
    errors: list[BaseException] = []

    def stream(sid: str) -> None:
        try:
            with httpx.Client(base_url=server.url, headers=headers, timeout=60) as c:
                for k in range(per_session):
                    i = k % len(jpegs)
                    t0 = time.perf_counter()
                    _post(c, sid, k, poses[i], jpegs[i])
                    with lock:
                        latencies.append(time.perf_counter() - t0)
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    threads = [threading.Thread(target=stream, args=(sid,)) for sid in ids]
    stages0, server_cpu0 = server.stage_sums(), server.cpu_seconds()
    client_cpu0, start = time.process_time(), time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    client_cpu = time.process_time() - client_cpu0
    server_cpu = server.cpu_seconds() - server_cpu0
    if errors:
        raise RuntimeError(f"a client stream failed: {errors[0]!r}")
    stages = _stage_means(stages0, server.stage_sums())
    n = len(latencies)
    ms = np.array(latencies) * 1e3
    return {
        "http_fps": n / wall,
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "server_cpu_ms": server_cpu / n * 1e3,
        "client_cpu_ms": client_cpu / n * 1e3,
        "stages_ms": stages,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="ONNX model (default: the shipped one, else untrained tiny)")
    p.add_argument("--frames", type=int, default=60, help="frames per measurement and session")
    p.add_argument(
        "--images", type=int, help="distinct rendered frames, cycled (default: --frames)"
    )
    p.add_argument("--sessions", default="1,4", help="concurrent sessions to measure")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (raw)")
    p.add_argument(
        "--fsync", choices=("on", "off", "both"), default="on", help="SELFSUP3D_FSYNC (on: default)"
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="extra service setting, e.g. SELFSUP3D_INTRA_OP_THREADS=1 (repeatable)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="uvicorn worker processes (as `selfsup3d serve --workers`; >1: no stage times)",
    )
    p.add_argument("--raw-chunks", type=int, default=3, help="raw chunks before and after")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args()
    args.images = args.frames if args.images is None else args.images
    try:
        counts = [int(s) for s in args.sessions.split(",")]
        extra = dict(e.split("=", 1) for e in args.env)
    except ValueError:
        p.error("--sessions: comma-separated integers; --env: NAME=VALUE")
    if min(counts) < 1 or min(args.frames, args.images, args.raw_chunks, args.workers) < 1:
        p.error("--sessions, --frames, --images, --raw-chunks and --workers must be ≥ 1")
    modes = {"on": [True], "off": [False], "both": [True, False]}[args.fsync]
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        model = _model(args.model, tmp)
        P, width, height, jpegs, poses = synthetic_frames(tmp, args.images)
        camera = {"P": P.ravel().tolist(), "width": width, "height": height}
        raw = _Raw(model, jpegs, Camera(P, width, height), args.threads)
        chunk = max(10, args.frames // 2)
        for fsync in modes:
            env = {"SELFSUP3D_FSYNC": str(fsync).lower(), **extra}
            server = _Server(model, tmp / f"store-{fsync}", env, args.workers)
            try:
                for n in counts:
                    raw.reset()
                    raw.measure(args.raw_chunks, chunk)
                    http = _http_run(server, camera, jpegs, poses, n, args.frames)
                    raw.measure(args.raw_chunks, chunk)
                    run_fps, pipe_fps = max(raw.run_chunks), max(raw.pipeline_chunks)
                    rows.append({
                        "fsync": fsync, "sessions": n, "raw_run_fps": run_fps,
                        "raw_pipeline_fps": pipe_fps,
                        "raw_run_cpu_ms": float(np.median(raw.run_cpu_ms)),
                        "raw_run_chunks_fps": raw.run_chunks,
                        "raw_pipeline_chunks_fps": raw.pipeline_chunks, **http,
                        "ratio_run": http["http_fps"] / run_fps,
                        "ratio_pipeline": http["http_fps"] / pipe_fps,
                    })  # fmt: skip
            finally:
                server.stop()
    _report(args, model, width, height, extra, rows)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1), encoding="utf-8")
    return 0


def _report(args, model: Path, width: int, height: int, extra: dict, rows: list[dict]) -> None:
    settings = ", ".join(f"{k}={v}" for k, v in extra.items()) or "service defaults"
    settings += f", {args.workers} uvicorn worker(s)"
    print(f"model {model.name}, {width}×{height} JPEG, {args.frames} frames per session and run, "
          f"{settings} (+ SELFSUP3D_FSYNC as in the table), {os.cpu_count()} CPUs, "
          f"raw: onnxruntime defaults, intra-op threads {args.threads or 'all'}\n")  # fmt: skip
    print("raw run = InferenceSession.run alone (batch 1, preprocessed input); raw pipeline = "
          "JPEG decode + letterbox + run + decode/NMS; HTTP = the whole service\n")  # fmt: skip
    print(
        "| fsync | sessions | raw run fps | raw pipeline fps | HTTP fps | HTTP / raw run "
        "| HTTP / raw pipeline | p50 ms | p95 ms | server CPU ms/frame | client CPU ms/frame |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {'on' if r['fsync'] else 'off'} | {r['sessions']} | {r['raw_run_fps']:.1f} | "
              f"{r['raw_pipeline_fps']:.1f} | {r['http_fps']:.1f} | {r['ratio_run']:.2f} | "
              f"{r['ratio_pipeline']:.2f} | {r['p50_ms']:.1f} | {r['p95_ms']:.1f} | "
              f"{r['server_cpu_ms']:.1f} | {r['client_cpu_ms']:.1f} |")  # fmt: skip
    stages = sorted({s for r in rows for s in r["stages_ms"]}, key=_stage_order)
    if not stages:
        print("\n(no per-stage times: each worker process has its own metrics)")
    else:
        _stage_table(rows, stages)
    cpu = float(np.median([r["raw_run_cpu_ms"] for r in rows]))
    print(f"\nraw run CPU: {cpu:.1f} ms per frame (all intra-op threads)")
    for r in rows:
        verdict = "met" if r["ratio_run"] >= TARGET else "NOT met"
        print(f"target HTTP ≥ {TARGET} × raw run, fsync {'on' if r['fsync'] else 'off'}, "
              f"{r['sessions']} session(s): {r['ratio_run']:.2f} — {verdict}")  # fmt: skip


def _stage_table(rows: list[dict], stages: list[str]) -> None:
    print("\nservice-side mean ms per frame (its own histograms; wall time, overlapping stages "
          "of concurrent frames add up to more than the wall clock):\n")  # fmt: skip
    print("| fsync | sessions | " + " | ".join(stages) + " |")
    print("| --- | ---: | " + " | ".join("---:" for _ in stages) + " |")
    for r in rows:
        cells = " | ".join(
            f"{r['stages_ms'][s]:.1f}" if s in r["stages_ms"] else "–" for s in stages
        )
        print(f"| {'on' if r['fsync'] else 'off'} | {r['sessions']} | {cells} |")


_ORDER = ("http", "total", "decode", "inference", "inference_wait", "model_run", "durable_wait",
          "map", "labels", "commit")  # fmt: skip


def _stage_order(stage: str) -> tuple[int, str]:
    return (_ORDER.index(stage) if stage in _ORDER else len(_ORDER), stage)


if __name__ == "__main__":
    raise SystemExit(main())
