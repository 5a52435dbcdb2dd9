"""Geometry, KITTI formats, association, fusion and reprojection (numpy, OpenCV, SciPy only).

Used by both ``trainer`` and ``service``; imports neither.
"""
