"""The landmark map's former home, kept so that its importers keep working.

The map is split by concept: :mod:`mapping.landmark_map` (the map: add frame, associate,
merge), :mod:`mapping.landmark` (the entity), :mod:`mapping.labeling` (labels of a frame),
:mod:`mapping.landmark_index` (which landmarks can take part in a frame),
:mod:`mapping.map_state` (state, deltas, parts), :mod:`mapping.depth_scale` and
:mod:`mapping.map_config` (the settings, by group).
"""

from mapping.landmark_map import FrameUpdate, LandmarkMap
from mapping.map_config import MapConfig

__all__ = ["FrameUpdate", "LandmarkMap", "MapConfig"]
