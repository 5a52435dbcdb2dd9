"""Relabel benchmark on real KITTI tracking ground truth and camera trajectories.

    python bench/relabel_kitti_tracking.py [--data DIR] [--sequences 0000-0010] [--seed 0]
                                           [--out runs/bench_relabel]

Prints markdown tables (single-frame self-annotation at a high and a low score threshold vs.
the relabel output) and writes report.md, results.json and per_interval.png to --out. The
logic lives in :mod:`mapping.benchmark.relabel_benchmark` (also ``selfsup3d bench-relabel``).
"""

from __future__ import annotations

import sys

from mapping.benchmark.cli_bench_relabel import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
