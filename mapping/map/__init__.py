"""The map's parts: its settings, the landmark, association, fusion, its indexes and its stored state."""
