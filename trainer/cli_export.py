"""``selfsup3d export``: a trained run → ONNX (optionally INT8-quantised).

    selfsup3d export --run runs/tiny --out model.onnx [--int8 --calib DIR]

``--int8`` writes static INT8 (onnxruntime QDQ) calibrated on ``--calib-images`` images of the
run's training data (or ``--calib``). The export itself is :func:`trainer.fit.export`.
"""

from __future__ import annotations

import sys

from selfsup3d.command import ArgumentParser, command
from trainer.fit import export

__all__ = ["main"]


@command("selfsup3d export")
def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="selfsup3d export", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="run directory or checkpoint")
    p.add_argument("--out", required=True, help="output .onnx")
    p.add_argument("--int8", action="store_true", help="static INT8 quantisation (QDQ)")
    p.add_argument("--calib", help="calibration data dir(s) (default: the run's training data)")
    p.add_argument("--calib-images", type=int, default=200)
    args = p.parse_args(argv)
    calib = args.calib.split(",") if args.calib else None
    out = export(args.run, args.out, int8=args.int8, calib=calib, calib_images=args.calib_images)
    print(f"wrote {out}", file=sys.stderr)
    return 0
