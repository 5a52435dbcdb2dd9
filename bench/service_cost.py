"""What a frame costs the service beyond the network, and what a second replica adds, in one run.

    .venv/bin/python bench/service_cost.py                    # all four parts, shipped model
    .venv/bin/python bench/service_cost.py --frames 120 --skip-replicas
    .venv/bin/python bench/service_cost.py --postgres postgresql://postgres@127.0.0.1:5432/postgres

One rendered synthetic target drive (``trainer.synth``, 1242×375, JPEG quality 90, its
poses), the shipped ``tiny`` model, everything measured in this one run:

* **(a) the network alone** — ``InferenceSession.run`` on preprocessed inputs, batch 1: with
  onnxruntime's defaults (all cores, spinning: the issue's reference) and with the service's
  own session options (:class:`service.inference.Detector`). CPU ms per frame of this
  process. The smaller of the two is "the network's CPU" in the ratios below.
* **(b) the in-process pipeline** — a frame request's work in a loop, one thread, no HTTP and
  no store: JPEG decode, inference with pre/post-processing, the landmark-map update (ORB on
  every detection, association, fusion, ``take_delta``) and the frame's labels. Also with
  fleet-side detections (the same detections, no image): the map update and labels alone.
* **(c) the service over HTTP** — ``selfsup3d serve`` in a subprocess (SQLite, fsync on),
  1 and 4 sessions streaming one frame at a time each, with images and with fleet-side
  detections (each session's frames are those the model gave for the images). Server CPU
  per frame is the server process's CPU time over the run divided by the frames.
* **(d) replicas** — 1 replica pinned to one core against 2 replicas pinned to one core
  each (``sched_setaffinity`` before exec, as ``taskset -c``), on one PostgreSQL database
  (created here, dropped after) and one blob directory; 2 sessions per replica, with images.
  The load generator is this process (the product's client). PostgreSQL's share is the
  CPU time of its processes over the run against everything measured. **The machine's own
  ceiling** for the same question is measured in the same run: (b)'s pipeline with images,
  in a process pinned to one core, alone and then as two such processes on one core each
  (no HTTP, no store, no client): what two cores give this work on this machine, against
  which the replicas' ratio is read.

The batched targets are also read against (b) doing a batch request's work (its labels
asked once a batch, at the batch's last revision, as the service answers one): what the
service costs beyond the same work, apart from what batching saves the work itself.

(c) also sends 1 session's frames in batches (``--batches``, default 8 and 32 frames per
POST …/frames/batch; one commit each), and (d) streams in batches of ``--replica-batch``.
Every stream goes through the product's client (:class:`service.client.Client`), whose
``stream_frames`` encodes a session's next batch while the last one is in flight.

Targets (from the fleet issue): server CPU per image frame ≤ 2.5× the network's; HTTP
frames/s at 1 session ≥ 0.85× (b), with images and with detections — in batches of 8 images
and of 32 fleet-side detection frames (issue 34); 2 replicas ≥ 1.7× 1, in batches. The
two batched frames/s targets are read from ``--pairs`` runs of (b) each followed at once by
its (c) (the median of their ratios): on a shared machine the speed of one stretch of a few
seconds differs from the next by more than the gap the target measures.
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
import uuid
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from service_throughput import proc_cpu_seconds, synthetic_frames, tree_cpu_seconds  # noqa: E402

from mapping.contracts.decoding import preprocess  # noqa: E402
from mapping.geometry.camera import Camera  # noqa: E402
from mapping.landmark_map import LandmarkMap  # noqa: E402
from mapping.map.config import MapConfig  # noqa: E402
from service.client import Client, Frame  # noqa: E402
from service.config import DEFAULT_MODEL_PATH  # noqa: E402
from service.images import decode_image  # noqa: E402
from service.inference import Detector  # noqa: E402
from trainer.service_process import ServiceProcess  # noqa: E402

CPU_TARGET, HTTP_TARGET, SCALING_TARGET = 2.5, 0.85, 1.7
# The batch size of each HTTP frames/s target (issue 34).
TARGET_BATCHES = {"images": 8, "detections": 32}


def _postgres_cpu() -> float:
    return proc_cpu_seconds(lambda _pid, _ppid, name: name.startswith("postgres"))


# -- (a) and (b) ---------------------------------------------------------------------------


def network_alone(model: Path, detector: Detector, inputs: list[np.ndarray], n: int) -> dict:
    """CPU ms per run: onnxruntime defaults, and the service's own options."""
    default = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    name = detector.spec.input_name
    out = {}
    for label, run in (
        ("onnxruntime defaults", lambda x: default.run(None, {name: x})),
        ("service options", detector.run),
    ):
        for x in inputs[:3]:
            run(x)
        best = []
        for _ in range(3):  # the least disturbed of three chunks
            cpu = time.process_time()
            for k in range(n):
                run(inputs[k % len(inputs)])
            best.append((time.process_time() - cpu) / n * 1e3)
        out[label] = min(best)
    return out


def pipeline(
    camera: Camera, jpegs, poses, detector: Detector, detections=None, batch: int = 1
) -> dict:
    """(b): frames/s and CPU ms per frame of a frame request's work, in a loop. ``batch`` > 1:
    the work of a batch request instead, each ``batch`` frames added, then their delta taken
    and their labels asked once, at the batch's last revision (as the service answers one)."""
    landmark_map = LandmarkMap(camera, MapConfig())
    found, pending = [], []
    start, cpu = time.perf_counter(), time.process_time()
    for k, T in enumerate(poses):
        if detections is None:
            image, _ = decode_image(jpegs[k], (camera.width, camera.height))
            dets, *_ = detector.detect(image, camera, 0.3, 0.5)
        else:
            image, dets = None, detections[k]
        landmark_map.add_frame(k, T, dets, image)
        pending.append(k)
        if len(pending) == batch or k == len(poses) - 1:
            landmark_map.take_delta()
            for i in pending:
                landmark_map.labels_for_frame(i)
            pending = []
        found.append(dets)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"fps": len(poses) / wall, "cpu_ms": cpu / len(poses) * 1e3, "detections": found}


def _write_frames(folder: Path, P: np.ndarray, width: int, height: int, jpegs, poses) -> None:
    """The drive as files, for the pipeline processes of :func:`two_core_ceiling`."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, jpeg in enumerate(jpegs):
        (folder / f"{k:06d}.jpg").write_bytes(jpeg)
    np.savez(folder / "drive.npz", P=P, size=np.array([width, height]), poses=np.asarray(poses))


def pipeline_worker(folder: Path, model: Path, cpu: int, passes: int) -> dict:
    """(b) with images in this process, pinned to core ``cpu`` (one inference thread)."""
    os.sched_setaffinity(0, {cpu})
    drive = np.load(folder / "drive.npz")
    camera = Camera(drive["P"], *(int(v) for v in drive["size"]))
    jpegs = [path.read_bytes() for path in sorted(folder.glob("*.jpg"))]
    detector = Detector(str(model), "bench", intra_op_threads=1)
    pipeline(camera, jpegs[:5], drive["poses"][:5], detector)  # warm-up
    runs = [pipeline(camera, jpegs, drive["poses"], detector) for _ in range(passes)]
    seconds = sum(len(jpegs) / r["fps"] for r in runs)
    return {
        "fps": passes * len(jpegs) / seconds,
        "cpu_ms": float(np.mean([r["cpu_ms"] for r in runs])),
    }


def two_core_ceiling(folder: Path, model: Path, passes: int = 2) -> dict:
    """(b)'s images pipeline pinned to one core alone, then two such processes on cores 0
    and 1 at once: frames/s of each, and what the second core adds."""

    def start(cpu: int) -> subprocess.Popen:
        argv = [sys.executable, __file__, "--pipeline-worker", str(folder), "--model",
                str(model), "--worker-cpu", str(cpu), "--worker-passes", str(passes)]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        return subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env=env)

    def result(proc: subprocess.Popen) -> dict:
        out, _ = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"a pipeline process failed (exit {proc.returncode})")
        return json.loads(out.strip().splitlines()[-1])

    alone = result(start(0))
    pair = [start(0), start(1)]
    both = [result(p) for p in pair]
    total = sum(r["fps"] for r in both)
    return {"alone": alone, "pair": both, "fps_pair": total, "ratio": total / alone["fps"]}


# -- (c) and (d): clients ------------------------------------------------------------------


def _frames(poses, jpegs, detections):
    """The session's frames as the product's client sends them (the image left out with
    detections), made as they are read."""
    for k, T in enumerate(poses):
        if detections is None:
            yield Frame(k, T, image=jpegs[k])
        else:
            yield Frame(k, T, detections=[d.as_wire() for d in detections[k]])


def stream(servers, camera_json, jpegs, poses, sessions: int, detections=None, batch=1) -> dict:
    """``sessions`` client threads, session s on ``servers[s % len(servers)]``, each sending
    its frames in order through the product's client: ``batch`` 1, one POST …/frames each
    (``Client.add_frame``), the next when the last is acknowledged; more,
    ``Client.stream_frames`` (POST …/frames/batch, one batch in flight, the next encoded
    meanwhile)."""
    clients = []
    for s in range(sessions):
        server = servers[s % len(servers)]
        c = Client(server.url, api_key=server.api_key, timeout=120)
        clients.append((c, c.create_session(camera_json)["id"]))
    errors: list[BaseException] = []
    sent = [0]

    def run(c: Client, sid: str) -> None:
        try:
            if batch == 1:
                for f in _frames(poses, jpegs, detections):
                    c.add_frame(sid, f.index, f.T_world_cam, image=f.image, detections=f.detections)
                    sent[0] += 1
            else:
                for _ in c.stream_frames(sid, _frames(poses, jpegs, detections), batch):
                    sent[0] += 1
        except BaseException as exc:  # reported by the caller
            errors.append(exc)

    threads = [threading.Thread(target=run, args=cs) for cs in clients]
    pids = {s.pid for s in servers}
    server0, pg0, client0 = tree_cpu_seconds(pids), _postgres_cpu(), time.process_time()
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    server, pg = tree_cpu_seconds(pids) - server0, _postgres_cpu() - pg0
    client = time.process_time() - client0
    for c, _ in clients:
        c.close()
    if errors:
        raise RuntimeError(f"a client stream failed: {errors[0]!r}")
    n = sent[0]
    return {
        "fps": n / wall,
        "server_cpu_ms": server / n * 1e3,
        "client_cpu_ms": client / n * 1e3,
        "postgres_cpu_ms": pg / n * 1e3,
        "batch": batch,
    }


@contextmanager
def postgres_database(admin_url: str):
    import psycopg
    from sqlalchemy.engine import make_url

    name = f"selfsup3d_bench_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(admin_url, autocommit=True, connect_timeout=5) as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(admin_url, autocommit=True) as admin:
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def replicas(model: Path, tmp: Path, url: str, count: int, env: dict) -> list[ServiceProcess]:
    """``count`` replicas on one database and blob directory, replica k pinned to core k."""
    started = []
    try:
        for k in range(count):
            env_k = {**env, "SELFSUP3D_DATABASE_URL": url, "SELFSUP3D_INTRA_OP_THREADS": "1"}
            p = ServiceProcess(tmp / "shared", model, tenant="bench", env=env_k, cpus={k},
                               log_path=tmp / f"replica{count}-{k}.log")  # fmt: skip
            started.append(p.start())
    except BaseException:
        for p in started:
            p.stop()
        raise
    return started


# -- report --------------------------------------------------------------------------------


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="ONNX model (default: the shipped one)")
    p.add_argument("--frames", type=int, default=80, help="frames per session")
    p.add_argument("--sessions", default="1,4", help="concurrent sessions for (c)")
    p.add_argument("--batches", default="8,32", help="batch sizes for (c), 1 session")
    p.add_argument("--replica-batch", type=int, default=8, help="batch size in (d)")
    p.add_argument(
        "--postgres",
        default=os.environ.get(
            "SELFSUP3D_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/postgres"
        ),
        help="PostgreSQL admin URL for (d) (a database is created and dropped)",
    )
    p.add_argument("--pairs", type=int, default=3,
                   help="(b)-then-(c) pairs per batched target row (the median ratio counts)")  # fmt: skip
    p.add_argument("--skip-replicas", action="store_true", help="leave out (d)")
    p.add_argument("--out", help="write the figures as JSON here")
    p.add_argument("--pipeline-worker", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--worker-cpu", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--worker-passes", type=int, default=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.pipeline_worker is not None:  # one process of two_core_ceiling()
        worker = pipeline_worker(args.pipeline_worker, Path(args.model), args.worker_cpu,
                                 args.worker_passes)  # fmt: skip
        print(json.dumps(worker))
        return 0
    model = Path(args.model) if args.model else DEFAULT_MODEL_PATH
    if not model.is_file():
        p.error(f"--model: no such file: {model}")
    counts = [int(s) for s in args.sessions.split(",")]
    batches = [int(b) for b in args.batches.split(",") if b]
    cores = len(os.sched_getaffinity(0))
    results: dict = {"cores": cores}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        P, width, height, jpegs, poses = synthetic_frames(tmp, args.frames)
        camera = Camera(P, width, height)
        camera_json = {"P": P.ravel().tolist(), "width": width, "height": height}
        detector = Detector(str(model), "bench")
        images = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs[:10]]
        inputs = [preprocess(image, detector.spec)[0] for image in images]

        results["a"] = network_alone(model, detector, inputs, 40)
        b_img = pipeline(camera, jpegs, poses, detector)
        detections = b_img.pop("detections")  # the model's, sent as fleet-side ones below
        b_det = pipeline(camera, jpegs, poses, detector, detections)
        b_det.pop("detections")
        results["b"] = {"images": b_img, "detections": b_det}
        results["c"] = {}
        server = ServiceProcess(tmp / "store", model, tenant="bench").start()
        try:
            for n in counts:
                results["c"][f"images, {n}"] = stream([server], camera_json, jpegs, poses, n)
                results["c"][f"detections, {n}"] = stream(
                    [server], camera_json, jpegs, poses, n, detections
                )
            for b in batches:
                results["c"][f"images, 1, batches of {b}"] = stream(
                    [server], camera_json, jpegs, poses, 1, batch=b
                )
                results["c"][f"detections, 1, batches of {b}"] = stream(
                    [server], camera_json, jpegs, poses, 1, detections, batch=b
                )
            results["pairs"], results["pairs_batched"] = {}, {}
            for kind, b in TARGET_BATCHES.items():
                if b not in batches:
                    continue
                dets = detections if kind == "detections" else None
                ratios, batched = [], []
                for _ in range(args.pairs):
                    inproc = pipeline(camera, jpegs, poses, detector, dets)
                    inproc_batched = pipeline(camera, jpegs, poses, detector, dets, batch=b)
                    http = stream([server], camera_json, jpegs, poses, 1, dets, batch=b)
                    ratios.append(http["fps"] / inproc["fps"])
                    batched.append(http["fps"] / inproc_batched["fps"])
                results["pairs"][f"{kind}, 1, batches of {b}"] = ratios
                results["pairs_batched"][f"{kind}, 1, batches of {b}"] = batched
        finally:
            server.stop()
        if not args.skip_replicas and cores >= 2:
            _write_frames(tmp / "drive", P, width, height, jpegs, poses)
            results["ceiling"] = two_core_ceiling(tmp / "drive", model)
            results["d"] = {}
            with postgres_database(args.postgres) as url:
                for count in (1, 2):
                    started = replicas(model, tmp / f"r{count}", url, count, {})
                    try:
                        results["d"][count] = stream(started, camera_json, jpegs, poses,
                                                     2 * count, batch=args.replica_batch)  # fmt: skip
                    finally:
                        for r in started:
                            r.stop()
    report(results, model, width, height, args.frames)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1, default=str), encoding="utf-8")
    return 0


def report(r: dict, model: Path, width: int, height: int, frames: int) -> None:
    net = min(r["a"].values())
    print(f"model {model.name}, {width}×{height} JPEG q90, {frames} frames per session, "
          f"{r['cores']} cores\n")  # fmt: skip
    print("| part | what | frames/s | CPU ms/frame | × network CPU |")
    print("| --- | --- | ---: | ---: | ---: |")
    for label, ms in r["a"].items():
        print(f"| (a) | network alone, {label} | – | {ms:.1f} | {ms / net:.2f} |")
    for label, row in r["b"].items():
        print(f"| (b) | in-process pipeline, {label} | {row['fps']:.1f} | {row['cpu_ms']:.1f} | "
              f"{row['cpu_ms'] / net:.2f} |")  # fmt: skip
    for label, row in r["c"].items():
        print(f"| (c) | HTTP, {label} (session(s), batches) | {row['fps']:.1f} | "
              f"{row['server_cpu_ms']:.1f} (+{row['client_cpu_ms']:.1f} client) | "
              f"{row['server_cpu_ms'] / net:.2f} |")  # fmt: skip
    for count, row in r.get("d", {}).items():
        total = row["server_cpu_ms"] + row["client_cpu_ms"] + row["postgres_cpu_ms"]
        print(f"| (d) | {count} replica(s) on {count} core(s), PostgreSQL, {2 * int(count)} "
              f"sessions, batches of {row['batch']} | {row['fps']:.1f} | {row['server_cpu_ms']:.1f} (PostgreSQL "
              f"{row['postgres_cpu_ms']:.1f} = {row['postgres_cpu_ms'] / total:.0%} of all, "
              f"client {row['client_cpu_ms']:.1f}) | {row['server_cpu_ms'] / net:.2f} |")  # fmt: skip
    if "ceiling" in r:
        ce = r["ceiling"]
        print(f"| ceiling | (b) images pinned to 1 core, alone / two processes on 2 cores | "
              f"{ce['alone']['fps']:.1f} / {ce['fps_pair']:.1f} | {ce['alone']['cpu_ms']:.1f} / "
              f"{np.mean([x['cpu_ms'] for x in ce['pair']]):.1f} | – |")  # fmt: skip
    print()
    server = r["c"].get("images, 1", {}).get("server_cpu_ms")
    if server is not None:
        ratio = server / net
        print(f"target: server CPU per image frame ≤ {CPU_TARGET}× the network's: "
              f"{ratio:.2f}× — {'met' if ratio <= CPU_TARGET else 'NOT met'}")  # fmt: skip
    for kind, batch in TARGET_BATCHES.items():
        b = r["b"][kind]
        label = f"{kind}, 1"
        if label in r["c"]:
            ratio = r["c"][label]["fps"] / b["fps"]
            print(f"HTTP frames/s against (b), {label}: {ratio:.2f}×")
        label = f"{kind}, 1, batches of {batch}"
        if label in r.get("pairs", {}):
            ratios = r["pairs"][label]
            ratio = float(np.median(ratios))
            each = ", ".join(f"{x:.2f}" for x in ratios)
            print(f"target: HTTP frames/s ≥ {HTTP_TARGET}× (b), {label}: {ratio:.2f}× (median of "
                  f"{len(ratios)} (b)-then-(c) pairs: {each}) — "
                  f"{'met' if ratio >= HTTP_TARGET else 'NOT met'}")  # fmt: skip
            batched = r["pairs_batched"][label]
            each = ", ".join(f"{x:.2f}" for x in batched)
            print(f"  against (b) doing a batch request's work (labels asked once a batch): "
                  f"{float(np.median(batched)):.2f}× ({each})")  # fmt: skip
    print("server CPU per frame against the network's, by batch size (1 session):")
    for kind in ("images", "detections"):
        by_batch = {1: r["c"].get(f"{kind}, 1")}
        by_batch |= {row["batch"]: row for label, row in r["c"].items()
                     if label.startswith(f"{kind}, 1, batches of ")}  # fmt: skip
        cells = [f"{b}: {row['server_cpu_ms']:.1f} ms = {row['server_cpu_ms'] / net:.2f}×"
                 for b, row in sorted(by_batch.items()) if row is not None]  # fmt: skip
        print(f"  {kind}: " + "; ".join(cells))
    if "d" in r:
        ratio = r["d"][2]["fps"] / r["d"][1]["fps"]
        print(f"target: 2 replicas ≥ {SCALING_TARGET}× 1 replica (batches of "
              f"{r['d'][2]['batch']}): {ratio:.2f}× — "
              f"{'met' if ratio >= SCALING_TARGET else 'NOT met'}")  # fmt: skip
        if "ceiling" in r:
            ceiling = r["ceiling"]["ratio"]
            print(
                f"  this machine's own ceiling for it (two pinned pipelines, no HTTP, store or "
                f"client): {ceiling:.2f}×; the replicas reach {ratio / ceiling:.0%} of it"
            )


if __name__ == "__main__":
    raise SystemExit(main())
