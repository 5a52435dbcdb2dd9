"""``selfsup3d demo``: the README's main job — the self-training experiment, quick preset.

Renders the embedded synthetic world, starts the labeling service, streams the unlabeled target
sequences into it over HTTP, fine-tunes the shipped baseline on the pulled labels (and the
controls), evaluates on held-out sequences and prints the table; the full report goes to
``runs/demo/report.md``. Extra arguments go to ``selfsup3d experiment``.
"""

from __future__ import annotations

__all__ = ["main"]


def main(argv: list[str]) -> int:
    from trainer.cli_experiment import main as experiment

    if not any(a == "--out" or a.startswith("--out=") for a in argv):
        argv = [*argv, "--out", "runs/demo"]
    if not any(a == "--preset" or a.startswith("--preset=") for a in argv):
        argv = [*argv, "--preset", "quick"]
    return experiment(argv)
