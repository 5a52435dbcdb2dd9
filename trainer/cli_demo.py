"""``selfsup3d demo``: the README's main job — the self-training experiment, quick preset.

Renders the embedded synthetic world, starts the labeling service, streams the unlabeled target
sequences into it over HTTP, fine-tunes the shipped baseline on the pulled labels (and the
controls), evaluates on held-out sequences and prints the table; the full report goes to
``runs/demo/report.md``. It takes every option of ``selfsup3d experiment``, with ``--out
runs/demo`` as the default.
"""

from __future__ import annotations

from selfsup3d.command import command

__all__ = ["main"]


@command("selfsup3d demo")
def main(argv: list[str]) -> int:
    from trainer.cli_experiment import build_parser, run

    parser = build_parser(prog="selfsup3d demo")
    parser.description = __doc__.split("\n\n")[0].replace("``", "")
    parser.set_defaults(out="runs/demo", preset="quick")
    return run(parser.parse_args(argv))
