"""The ``selfsup3d`` console script.

Each subcommand lives in the package that owns it and is imported only when it is run, so
``mapping`` and ``service`` commands work on a machine without torch. A subcommand module
exposes ``main(argv: list[str]) -> int``, is named after its command (``cli_<command>``)
and wraps its ``main`` in :func:`selfsup3d.command.command` (a domain error: exit 2, one line).
"""

from __future__ import annotations

import importlib
import sys

# name -> (module that implements it, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "relabel": ("mapping.cli_relabel", "Fuse per-frame detections into landmarks; write labels."),
    "bench-relabel": (
        "mapping.benchmark.cli_bench_relabel",
        "Relabel benchmark on KITTI tracking data.",
    ),
    "synth": ("trainer.synth.cli", "Render synthetic KITTI-format datasets and sequences."),
    "train": ("trainer.cli_train", "Train the detector on KITTI object layout data."),
    "eval": ("trainer.cli_eval", "Evaluate a model (the paper's depth/viewpoint tables)."),
    "export": ("trainer.cli_export", "Export a trained run to ONNX."),
    "finetune": ("trainer.cli_finetune", "Fine-tune on labels pulled from the service."),
    "experiment": ("trainer.cli_experiment", "Run the self-training experiment."),
    "demo": ("trainer.cli_demo", "The main job (README): run the quick experiment."),
    "serve": ("service.cli_serve", "Start the labeling service."),
    "upload": ("service.cli_upload", "Upload a drive log to a running service."),
    "labels": ("service.cli_labels", "Download a session's labels from the service."),
}


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: selfsup3d COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run 'selfsup3d COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in {"-h", "--help", "help"}:
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"selfsup3d: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, _ = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        print(
            f"selfsup3d {name}: needs the module {exc.name!r}, which is not installed "
            f"(install the extra that provides it, e.g. pip install 'selfsup3d[all]')",
            file=sys.stderr,
        )
        return 2
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
