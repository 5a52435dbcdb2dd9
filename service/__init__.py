"""The labeling service (FastAPI + onnxruntime; never imports torch)."""

__version__ = "0.1.0"
