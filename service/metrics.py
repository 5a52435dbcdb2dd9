"""Prometheus metrics of one service instance (own registry, so several apps can coexist)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

__all__ = ["Metrics"]

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    """Counters, histograms and gauges exported on ``/metrics``."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames = Counter(
            "selfsup3d_frames_total",
            "Frames committed, by source of detections (model|precomputed) and outcome.",
            ["source", "outcome"],
            registry=r,
        )
        self.frame_stage_seconds = Histogram(
            "selfsup3d_frame_stage_seconds",
            "Time per frame spent in each stage: decode (checks, JPEG/PNG decode), inference "
            "(preprocess + onnxruntime + decoding; within it inference_wait for a slot and "
            "model_run in onnxruntime), durable_wait (image fsync outlasting inference), map "
            "(association + fusion), commit (until durable), labels (overlaps commit), total.",
            ["stage"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.http_requests = Counter(
            "selfsup3d_http_requests_total",
            "HTTP requests by method, route template and status code.",
            ["method", "route", "status"],
            registry=r,
        )
        self.http_seconds = Histogram(
            "selfsup3d_http_request_seconds",
            "HTTP request latency by method and route template.",
            ["method", "route"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.errors = Counter(
            "selfsup3d_errors_total",
            "Requests answered with an error, by error class.",
            ["kind"],
            registry=r,
        )
        self.inference_queue = Gauge(
            "selfsup3d_inference_queue_depth",
            "Frames waiting for an inference slot.",
            registry=r,
        )
        self.conflicts = Counter(
            "selfsup3d_commit_conflicts_total",
            "Frame commits retried because another worker updated the session first.",
            registry=r,
        )
        self.model_failures = Counter(
            "selfsup3d_model_failures_total",
            "Models marked failed after an error at run time (the previous model serves).",
            registry=r,
        )
        self.lock_timeouts = Counter(
            "selfsup3d_session_lock_timeouts_total",
            "Requests that gave up waiting for their session's lock (503 + Retry-After).",
            registry=r,
        )
        self.dropped = Counter(
            "selfsup3d_requests_dropped_total",
            "Heavy requests not run, by reason: queue_full (shed at once, 503), queue_timeout "
            "(waited too long for a slot, 503), client_gone (the client left before the work "
            "started; nothing was committed).",
            ["reason"],
            registry=r,
        )
        self.admission_inflight = Gauge(
            "selfsup3d_admission_inflight", "Heavy requests holding an admission slot.", registry=r
        )
        self.admission_queued = Gauge(
            "selfsup3d_admission_queued",
            "Heavy requests waiting for an admission slot.",
            registry=r,
        )
        self.jobs = Gauge(
            "selfsup3d_background_jobs", "Background jobs queued or running.", registry=r
        )

    def queue_wait(self, delta: int) -> None:
        """Callback for :class:`service.inference.Detector`: +1 waiting, -1 done waiting."""
        self.inference_queue.inc(delta)

    def render(self) -> bytes:
        return generate_latest(self.registry)
