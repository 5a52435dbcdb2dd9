"""Geometry: transforms, the camera, 3D boxes, reprojection of landmarks, triangulation."""
