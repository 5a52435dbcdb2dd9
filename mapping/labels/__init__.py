"""The label policy: which landmark labels which frame, and what the map calibrates from its drive."""
