"""selfsup3d: self-supervised 3D labels from driving logs (entry point package)."""

__version__ = "0.1.0"
