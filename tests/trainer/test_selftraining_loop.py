"""The self-training loop end to end, at smoke size, through the real HTTP service.

Renders a tiny synthetic world, trains a one-epoch baseline, starts ``selfsup3d serve`` as a
subprocess, streams the unlabeled sequences into it over HTTP, pulls the labeled datasets back,
fine-tunes every variant, evaluates on held-out sequences and hot-swaps the proposed model in.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from trainer.experiment import make_config, run_experiment


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("experiment")
    report = run_experiment(make_config("smoke", out, threads=2, workers=1))
    return out, report


def test_fine_tuned_model_changed_and_was_activated(smoke):
    out, report = smoke
    baseline, proposed = out / "models" / "baseline.onnx", out / "models" / "split0-proposed.onnx"
    assert proposed.is_file() and _sha(proposed) != _sha(baseline)
    service_model = report["service_model"]
    assert service_model["active"] == service_model["uploaded"]["version"]
    assert service_model["uploaded"]["sha256"] == _sha(proposed)


def test_metrics_were_computed_on_held_out_frames(smoke):
    out, report = smoke
    cfg = report["config"]["world"]
    split = report["splits"][0]
    expected = cfg["eval_sequences"] * cfg["eval_frames"]
    assert split["eval_frames"] == expected
    variants = ("baseline", "naive", "naive_no_heading", "proposed", "proposed_sigma", "reviewed",
                "upper")  # fmt: skip
    for variant in variants:
        assert split["results"][variant]["tables"]["n_frames"] == expected
    # Moderate cars at the rendered scale (25 px at KITTI's 375 px image height).
    assert split["results"]["baseline"]["min_height_px"] == pytest.approx(25.0 * 0.25, rel=0.01)
    # The common set is the same cars for every model, no more than any model matched.
    cars = {v: c["cars"] for v, c in split["common"].items()}
    assert len(set(cars.values())) == 1
    for variant, result in split["results"].items():
        assert cars[variant] <= len(result["pairs"]["car"])
    # No held-out image was in any training set (pulled from the service or written locally).
    held_out = {_sha(p) for p in (out / "split0" / "eval" / "image_2").iterdir()}
    trained = {
        _sha(p)
        for folder in (out / "split0").glob("**/image_2")
        if "eval" not in folder.parts
        for p in folder.iterdir()
    }
    trained |= {_sha(p) for p in (out / "data" / "source" / "image_2").iterdir()}
    assert trained and held_out and not held_out & trained


def test_labels_were_pulled_from_the_service(smoke):
    out, report = smoke
    pulled = sorted((out / "split0" / "pulled").iterdir())
    assert [p.name.split("-")[0] for p in pulled] == ["proposed", "proposed_sigma", "reviewed"]
    manifest = json.loads((pulled[0] / "manifest.json").read_text())
    assert (
        manifest["revision"] >= 1
        and len(manifest["frames"]) == report["config"]["world"]["train_frames"]
    )
    assert set(report["splits"][0]["label_quality"]) == {
        "naive",
        "proposed",
        "proposed_sigma",
        "reviewed",
        "upper",
    }
    # The simulated reviewer corrected the proposed labels through the service: its labels
    # are at least as good as the ones it started from, and the frames it brought to the
    # target are marked reviewed in what the trainer pulled.
    quality = report["splits"][0]["label_quality"]
    assert quality["reviewed"]["recall"] >= quality["proposed"]["recall"]
    (review,) = report["splits"][0]["review"]
    assert review["corrections"] > 0
    reviewed = json.loads((pulled[2] / "manifest.json").read_text())["reviewed_frames"]
    assert reviewed == (list(range(len(manifest["frames"]))) if review["reached"] else [])
    # The ground truth scores perfectly against itself: the label-quality plumbing is honest.
    upper = report["splits"][0]["label_quality"]["upper"]
    assert upper["precision"] == 1.0 and upper["recall"] == 1.0


def test_the_control_is_written_for_every_naive_frame(smoke):
    out, _ = smoke
    split = out / "split0"
    naive = sorted(p.name for p in (split / "labels_naive" / "label_2").iterdir())
    control = sorted(p.name for p in (split / "labels_naive_no_heading" / "label_2").iterdir())
    assert naive and control == naive


def test_report_files(smoke):
    out, _ = smoke
    text = (out / "report.md").read_text()
    assert "## Summary" in text and "upper bound" in text and "The simulated review" in text
    assert "The same cars for every model" in text
    assert (out / "metrics.png").stat().st_size > 1000
    assert (out / "error_vs_depth.png").stat().st_size > 1000
    frames = sorted(out.glob("labels_*.png"))  # three panels with captions, and a legend
    assert frames and all(f.name in text for f in frames)


def test_report_with_a_variant_in_one_split_only(smoke, tmp_path):
    """The reviewed variant runs in the first ``labeling.review_splits`` splits only: the
    report (tables and plots) takes a split without it."""
    import copy

    from trainer.report import write_report

    out, report = smoke
    assert "reviewed" in report["splits"][0]["results"]
    second = copy.deepcopy(report["splits"][0])
    second["split"] = 1
    for part in ("results", "common"):
        (second.get(part) or {}).pop("reviewed", None)
    write_report(tmp_path, {**report, "splits": [report["splits"][0], second]}, out / "data")
    text = (tmp_path / "report.md").read_text()
    assert "(split 0 only)" in text and (tmp_path / "metrics.png").stat().st_size > 1000


def test_finetune_cli_pulls_from_a_live_service_and_activates(smoke, tmp_path, capsys):
    from service.client import Client
    from trainer.cli_finetune import main as finetune_main
    from trainer.selftrain import load_sequences, stream_sequence
    from trainer.service_process import ServiceProcess

    out, _ = smoke
    baseline_run = out / "runs" / "baseline"
    seq = load_sequences(out / "data" / "split0" / "target_train")[0]
    with ServiceProcess(tmp_path / "svc", model=out / "models" / "baseline.onnx") as svc:
        client = Client(svc.url, api_key=svc.api_key)
        # Fleet-side detections: the ground truth stands in for an on-board detector.
        truth = {
            k: [d.with_(score=0.9) for d in v if d.type == "Car"]
            for k, v in seq.ground_truth.items()
        }
        sid, _ = stream_sequence(client, seq, "fleet", {}, detections=truth)
        before = client.models()["active"]
        argv = ["--from-server", svc.url, "--sessions", sid, "--init", str(baseline_run)]
        argv += ["--source", str(out / "data" / "source"), "--out", str(tmp_path / "ft")]
        argv += ["--epochs", "1", "--epoch-size", "8", "--export", str(tmp_path / "ft.onnx")]
        assert finetune_main([*argv, "--api-key", "wrong"]) == 2
        assert "401" in capsys.readouterr().err
        assert finetune_main([*argv, "--api-key", svc.api_key, "--activate"]) == 0
        after = client.models()["active"]
        assert after != before and after == _sha(tmp_path / "ft.onnx")[:16]
        assert (tmp_path / "ft" / "pulled" / sid / "manifest.json").is_file()
        missing = [*argv, "--api-key", svc.api_key]
        missing[missing.index(sid)] = "no-such-session"
        assert finetune_main(missing) == 2
        assert "404" in capsys.readouterr().err
