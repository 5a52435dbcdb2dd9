"""The synthetic driving world: KITTI-format datasets and posed sequences with ground truth.

Plain numpy + OpenCV (no torch), so the service's tests and benchmarks can render data too.
"""

from trainer.synth.domains import DOMAINS, DomainPreset, get_domain
from trainer.synth.labels import LabelConfig
from trainer.synth.render import Frame
from trainer.synth.scenes import (
    frame_seed,
    kitti_camera,
    render_dataset_frame,
    render_drive_frame,
    render_frame,
    render_labeled_frame,
    simulate_drive,
)
from trainer.synth.writers import GENERATOR_VERSION, write_dataset, write_sequences

__all__ = [
    "DOMAINS",
    "GENERATOR_VERSION",
    "DomainPreset",
    "Frame",
    "LabelConfig",
    "frame_seed",
    "get_domain",
    "kitti_camera",
    "render_dataset_frame",
    "render_drive_frame",
    "render_frame",
    "render_labeled_frame",
    "simulate_drive",
    "write_dataset",
    "write_sequences",
]
