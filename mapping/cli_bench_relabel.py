"""``selfsup3d bench-relabel``: the relabel benchmark (see :mod:`mapping.relabel_benchmark`)."""

from __future__ import annotations

from mapping.relabel_benchmark import main

__all__ = ["main"]
