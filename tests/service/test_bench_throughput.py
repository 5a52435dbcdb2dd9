"""bench/service_throughput.py: one tiny end-to-end run, its metrics parsing, its bad input."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import pytest

from tests.service.conftest import ROOT

BENCH = ROOT / "bench" / "service_throughput.py"


def _bench_module():
    spec = importlib.util.spec_from_file_location("service_throughput", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_parse_stage_sums_reads_the_service_histograms():
    text = "\n".join([
        "# HELP selfsup3d_frame_stage_seconds Time per frame",
        'selfsup3d_frame_stage_seconds_bucket{le="0.1",stage="map"} 3.0',
        'selfsup3d_frame_stage_seconds_sum{stage="map"} 0.25',
        'selfsup3d_frame_stage_seconds_count{stage="map"} 5.0',
        'selfsup3d_frame_stage_seconds_sum{stage="commit"} 0.05',
        'selfsup3d_frame_stage_seconds_count{stage="commit"} 5.0',
        'selfsup3d_http_request_seconds_sum{method="POST",route="/v1/sessions/{session_id}/frames"} 0.5',
        'selfsup3d_http_request_seconds_count{method="POST",route="/v1/sessions/{session_id}/frames"} 5.0',
        'selfsup3d_http_request_seconds_sum{method="GET",route="/v1/sessions/{session_id}/frames"} 9.0',
        'selfsup3d_http_request_seconds_sum{method="POST",route="/v1/sessions"} 7.0',
    ])  # fmt: skip
    bench = _bench_module()
    sums = bench.parse_stage_sums(text)
    assert sums == {"map": (0.25, 5), "commit": (0.05, 5), "http": (0.5, 5)}
    later = {"map": (0.45, 7), "commit": (0.05, 5), "http": (0.7, 7)}
    means = bench._stage_means(sums, later)
    assert means == pytest.approx({"map": 100.0, "http": 100.0})  # commit: no new frames


def test_a_tiny_run_reports_every_figure(tmp_path):
    out = tmp_path / "result.json"
    cmd = [sys.executable, str(BENCH), "--frames", "3", "--images", "3", "--sessions", "1,2",
           "--raw-chunks", "1", "--fsync", "off", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(out.read_text())
    assert [(r["sessions"], r["fsync"]) for r in rows] == [(1, False), (2, False)]
    for r in rows:
        assert r["raw_run_fps"] > 0 and r["raw_pipeline_fps"] > 0 and r["http_fps"] > 0
        assert r["ratio_run"] == pytest.approx(r["http_fps"] / r["raw_run_fps"])
        assert (
            r["raw_run_fps"] == max(r["raw_run_chunks_fps"]) and len(r["raw_run_chunks_fps"]) == 2
        )
        assert 0 < r["p50_ms"] <= r["p95_ms"] and r["server_cpu_ms"] > 0
        for stage in ("http", "total", "decode", "inference", "model_run", "map", "commit"):
            assert r["stages_ms"][stage] > 0, stage
    assert "target HTTP ≥ 0.85 × raw run" in proc.stdout
    assert "| off | 2 |" in proc.stdout


@pytest.mark.parametrize(
    "args", [["--sessions", "0"], ["--sessions", "a"], ["--frames", "0"], ["--env", "NOEQUALS"]]
)
def test_bad_arguments_exit_2(args):
    proc = subprocess.run([sys.executable, str(BENCH), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2 and "error" in proc.stderr
