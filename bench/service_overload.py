"""Labeling service under overload: goodput at 2× capacity, shed and abandoned work, /healthz.

    .venv/bin/python bench/service_overload.py                  # ≈ 45 s: 8 s capacity, 15 s at 2×
    .venv/bin/python bench/service_overload.py --factor 3 --timeout 1 --out /tmp/o.json
    cd /tmp/old && PYTHONPATH=$PWD /work/main/.venv/bin/python /work/main/bench/service_overload.py

The service is ``selfsup3d serve`` in a subprocess with its defaults (``--env`` adds settings);
run from another checkout with ``PYTHONPATH`` pointing at it, that checkout's service runs
(the header says which). Frames are a rendered synthetic drive (``trainer.synth``) at KITTI's 1242×375,
sent as JPEG with their poses, one multipart POST per frame, as in
``bench/service_throughput.py``.

1. **Capacity**: ``--capacity-clients`` clients, each streaming its own session one frame at
   a time (the next when the previous is answered), for ``--capacity-s`` seconds: frames/s.
2. **Overload**: an open-loop load of ``--factor`` × capacity frames/s (evenly spaced
   arrivals, whatever the answers) over ``--sessions`` sessions, each request by a client
   that gives up after ``--timeout`` seconds, for ``--overload-s`` seconds; meanwhile
   ``/healthz`` is probed every 0.25 s (same timeout).
3. **Drain**: after the last request the bench waits until no more frames are being committed
   (at most ``--drain-s``), then lists every session's frames.

Printed: offered requests; **goodput** = answered 2xx within the timeout / offered (and as
frames/s next to capacity); shed (503 or 429); timed out on the client; other errors;
**abandoned-committed** = frames committed although their client had given up (work wasted
on nobody); answered-late; the /healthz probe latencies (p50 / p95 / max, timeouts); the
server's ``selfsup3d_requests_dropped_total`` when it has one.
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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.service_throughput import synthetic_frames  # noqa: E402
from service.config import DEFAULT_MODEL_PATH  # noqa: E402
from trainer.service_process import ServiceProcess  # noqa: E402


@dataclass
class Outcome:
    """One request of the overload phase."""

    session: str
    index: int
    sent: float  # seconds since the phase began
    latency: float | None  # None: the client gave up (timeout) or the connection failed
    status: int | None
    error: str | None = None


def _frames(tmp: Path, n: int) -> tuple[dict, list[bytes], np.ndarray]:
    """(camera JSON, n JPEG frames, their poses) of a rendered synthetic drive."""
    P, width, height, jpegs, poses = synthetic_frames(tmp, n)
    return {"P": P.ravel().tolist(), "width": width, "height": height}, jpegs, poses


def _post(c: httpx.Client, sid: str, index: int, T: np.ndarray, jpeg: bytes) -> httpx.Response:
    meta = {"index": index, "T_world_cam": T.ravel().tolist()}
    return c.post(
        f"/v1/sessions/{sid}/frames",
        data={"meta": json.dumps(meta)},
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
    )


def _sessions(c: httpx.Client, camera: dict, n: int) -> list[str]:
    return [c.post("/v1/sessions", json={"camera": camera}).json()["id"] for _ in range(n)]


def measure_capacity(svc, camera, jpegs, poses, clients: int, seconds: float) -> float:
    """Frames/s with ``clients`` closed-loop clients, one session each."""
    headers = {"Authorization": f"Bearer {svc.api_key}"}
    with httpx.Client(base_url=svc.url, headers=headers, timeout=60) as c:
        ids = _sessions(c, camera, clients)
        for sid in ids:  # warm-up (not timed): first touch of each session
            _post(c, sid, 10**6, poses[0], jpegs[0]).raise_for_status()
    done = [0] * clients
    stop = time.perf_counter() + seconds

    def stream(k: int) -> None:
        with httpx.Client(base_url=svc.url, headers=headers, timeout=60) as c:
            i = 0
            while time.perf_counter() < stop:
                j = i % len(jpegs)
                _post(c, ids[k], i, poses[j], jpegs[j]).raise_for_status()
                done[k] += 1
                i += 1

    start = time.perf_counter()
    threads = [threading.Thread(target=stream, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / (time.perf_counter() - start)


def overload(svc, camera, jpegs, poses, rate: float, seconds: float, sessions: int, timeout):
    """The open-loop phase; returns (outcomes, /healthz latencies or None per probe, ids)."""
    headers = {"Authorization": f"Bearer {svc.api_key}"}
    with httpx.Client(base_url=svc.url, headers=headers, timeout=60) as c:
        ids = _sessions(c, camera, sessions)
    local = threading.local()
    outcomes: list[Outcome] = []
    lock = threading.Lock()
    t0 = time.perf_counter()

    def send(j: int) -> None:
        if not hasattr(local, "client"):
            local.client = httpx.Client(base_url=svc.url, headers=headers, timeout=timeout)
        sid, index = ids[j % sessions], j // sessions
        k = index % len(jpegs)
        sent = time.perf_counter()
        outcome = Outcome(sid, index, sent - t0, None, None)
        try:
            r = _post(local.client, sid, index, poses[k], jpegs[k])
            outcome.latency, outcome.status = time.perf_counter() - sent, r.status_code
        except httpx.TimeoutException:
            outcome.error = "timeout"
        except httpx.HTTPError as exc:
            outcome.error = type(exc).__name__
        with lock:
            outcomes.append(outcome)

    probes: list[float | None] = []
    stop = threading.Event()

    def probe() -> None:
        while not stop.wait(0.25):
            start = time.perf_counter()
            try:
                httpx.get(svc.url + "/healthz", timeout=timeout).raise_for_status()
                probes.append(time.perf_counter() - start)
            except httpx.HTTPError:
                probes.append(None)

    prober = threading.Thread(target=probe)
    prober.start()
    total = int(rate * seconds)
    workers = max(16, int(rate * timeout * 1.5) + 8)  # enough for every request in flight
    with ThreadPoolExecutor(workers) as pool:
        for j in range(total):
            delay = t0 + j / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            pool.submit(send, j)
        stop.set()
    prober.join()
    return outcomes, probes, ids


def drain(svc, ids: list[str], seconds: float) -> tuple[dict[str, set[int]], float, str]:
    """Waits until the committed frame count stops growing (1 s), at most ``seconds``;
    returns (committed indices per session, seconds waited, /metrics text)."""
    headers = {"Authorization": f"Bearer {svc.api_key}"}
    start = time.perf_counter()
    with httpx.Client(base_url=svc.url, headers=headers, timeout=120) as c:

        def count() -> int:
            return sum(c.get(f"/v1/sessions/{sid}").json()["frames"] for sid in ids)

        last, still = count(), time.perf_counter()
        while time.perf_counter() - start < seconds:
            time.sleep(0.25)
            now = count()
            if now != last:
                last, still = now, time.perf_counter()
            elif time.perf_counter() - still > 1.0:
                break
        committed = {sid: set(c.get(f"/v1/sessions/{sid}/frames").json()["indices"]) for sid in ids}
        metrics = c.get("/metrics").text
    return committed, time.perf_counter() - start, metrics


def summarize(outcomes, probes, committed, timeout: float, seconds: float) -> dict:
    in_time = [o for o in outcomes if o.status is not None and 200 <= o.status < 300]
    in_time = [o for o in in_time if o.latency <= timeout]
    gave_up = [o for o in outcomes if o.status is None]
    abandoned = [o for o in gave_up if o.index in committed[o.session]]
    answered = [p for p in probes if p is not None]
    return {
        "offered": len(outcomes),
        "goodput": len(in_time) / max(1, len(outcomes)),
        "goodput_fps": len(in_time) / seconds,
        "answered_2xx": sum(1 for o in outcomes if o.status is not None and o.status < 300),
        "shed": sum(1 for o in outcomes if o.status in (429, 503)),
        "client_timeouts": sum(1 for o in gave_up if o.error == "timeout"),
        "connection_errors": sum(1 for o in gave_up if o.error != "timeout"),
        "other_status": sum(1 for o in outcomes if o.status and o.status >= 300)
        - sum(1 for o in outcomes if o.status in (429, 503)),
        "abandoned_committed": len(abandoned),
        "p50_ok_ms": float(np.percentile([o.latency for o in in_time], 50) * 1e3)
        if in_time
        else None,
        "healthz_probes": len(probes),
        "healthz_timeouts": sum(1 for p in probes if p is None),
        "healthz_ms": {
            "p50": float(np.percentile(answered, 50) * 1e3),
            "p95": float(np.percentile(answered, 95) * 1e3),
            "max": float(max(answered) * 1e3),
        }
        if answered
        else None,
    }


def _dropped(metrics: str) -> dict[str, float]:
    out = {}
    for line in metrics.splitlines():
        if line.startswith("selfsup3d_requests_dropped_total{"):
            reason = line.split('reason="', 1)[1].split('"', 1)[0]
            out[reason] = float(line.rsplit(" ", 1)[1])
    return out


def _service_source() -> str:
    """Where the subprocess's ``service`` package comes from (PYTHONPATH may point elsewhere)."""
    code = "import service, os; print(os.path.dirname(os.path.dirname(service.__file__)))"
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=os.getcwd()
    ).stdout.strip()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="ONNX model (default: the shipped one)")
    p.add_argument("--capacity-clients", type=int, default=4, help="closed-loop clients")
    p.add_argument("--capacity-s", type=float, default=8.0, help="capacity phase, seconds")
    p.add_argument("--factor", type=float, default=2.0, help="offered load / capacity")
    p.add_argument("--overload-s", type=float, default=15.0, help="overload phase, seconds")
    p.add_argument("--sessions", type=int, default=16, help="sessions the overload spreads over")
    p.add_argument("--timeout", type=float, default=2.0, help="client timeout, seconds")
    p.add_argument("--drain-s", type=float, default=20.0, help="longest wait for the backlog")
    p.add_argument("--frames", type=int, default=40, help="rendered frames (cycled)")
    p.add_argument("--env", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args()
    try:
        extra = dict(e.split("=", 1) for e in args.env)
    except ValueError:
        p.error("--env: NAME=VALUE")
    model = Path(args.model) if args.model else DEFAULT_MODEL_PATH
    if not model.is_file():
        p.error(f"no model at {model}")
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        camera, jpegs, poses = _frames(tmp, args.frames)
        with ServiceProcess(tmp / "store", model, tenant="bench", env=extra) as svc:
            capacity = measure_capacity(
                svc, camera, jpegs, poses, args.capacity_clients, args.capacity_s
            )
            rate = args.factor * capacity
            outcomes, probes, ids = overload(
                svc, camera, jpegs, poses, rate, args.overload_s, args.sessions, args.timeout
            )
            committed, drained_s, metrics = drain(svc, ids, args.drain_s)
    result = summarize(outcomes, probes, committed, args.timeout, args.overload_s)
    result.update(
        capacity_fps=capacity,
        offered_fps=rate,
        drain_s=drained_s,
        server_dropped=_dropped(metrics),
        service_source=_service_source(),
        settings=extra,
        wall_s=time.perf_counter() - started,
    )
    _report(args, result)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1), encoding="utf-8")
    return 0


def _report(args, r: dict) -> None:
    settings = ", ".join(f"{k}={v}" for k, v in r["settings"].items()) or "service defaults"
    print(f"service from {r['service_source']}, {settings}, {os.cpu_count()} CPUs, "
          f"client timeout {args.timeout:g} s, total {r['wall_s']:.0f} s\n")  # fmt: skip
    print(f"capacity: {r['capacity_fps']:.1f} frames/s ({args.capacity_clients} closed-loop "
          f"clients); offered {r['offered_fps']:.1f} frames/s ({args.factor:g}×) for "
          f"{args.overload_s:g} s over {args.sessions} sessions\n")  # fmt: skip
    h = r["healthz_ms"] or {"p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    print("| offered | answered in time | goodput | goodput fps | shed (503/429) | client "
          "timeouts | conn. errors | abandoned-committed | /healthz p50 / p95 / max ms | "
          "/healthz timeouts |")  # fmt: skip
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    answered = round(r["goodput"] * r["offered"])
    print(f"| {r['offered']} | {answered} | {r['goodput']:.2f} | {r['goodput_fps']:.1f} | "
          f"{r['shed']} | {r['client_timeouts']} | {r['connection_errors']} | "
          f"{r['abandoned_committed']} | {h['p50']:.1f} / {h['p95']:.1f} / {h['max']:.1f} | "
          f"{r['healthz_timeouts']} of {r['healthz_probes']} |")  # fmt: skip
    dropped = ", ".join(f"{k} {v:g}" for k, v in sorted(r["server_dropped"].items()))
    print(f"\nserver-side drops: {dropped or '(no such metric)'}; backlog drained in "
          f"{r['drain_s']:.1f} s after the last request")  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
