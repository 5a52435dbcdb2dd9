"""``selfsup3d bench-relabel``: the relabel benchmark (see :mod:`mapping.relabel_benchmark`)."""

from __future__ import annotations

from mapping.relabel_benchmark import main as _benchmark_main

__all__ = ["main"]


def main(argv: list[str]) -> int:
    return _benchmark_main(argv)
