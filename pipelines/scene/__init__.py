"""Cameras, poses and COLMAP models (conventions: COLMAP world-to-camera, OpenCV axes x right, y down, z forward)."""
