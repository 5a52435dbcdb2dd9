"""The relabel benchmark and its simulated detectors; no other part of mapping imports it."""
