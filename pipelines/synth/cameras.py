"""Pinhole cameras on an arc around the scene.

Convention (recorded here, where it is made): COLMAP world-to-camera, x_cam = R · x_world + t, OpenCV
camera axes (x right, y down, z forward). Pixel (col, row) covers [col, col+1) × [row, row+1) in COLMAP's
continuous image coordinates, so its centre is (col + 0.5, row + 0.5) and the principal point of a
centred camera is (W/2, H/2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    name: str          # image file name, e.g. "0000.png"
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R: np.ndarray      # [3, 3] world-to-camera rotation
    t: np.ndarray      # [3] world-to-camera translation

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, c = −Rᵀ t."""
        return -self.R.T @ self.t

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points [N, 3] world → (uv [N, 2] continuous COLMAP pixel coordinates, z [N] camera depth)."""
        cam = points @ self.R.T + self.t
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * cam[:, 0] / z + self.cx
            v = self.fy * cam[:, 1] / z + self.cy
        return np.stack([u, v], axis=1), z

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit world directions through every pixel centre, row-major, and their camera-z per unit length.

        Returns (directions [H·W, 3], z_per_unit [H·W]): a point at ray distance s has z-depth s · z_per_unit.
        """
        cols, rows = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        x = (cols.ravel() - self.cx) / self.fx
        y = (rows.ravel() - self.cy) / self.fy
        d_cam = np.stack([x, y, np.ones_like(x)], axis=1)
        norm = np.linalg.norm(d_cam, axis=1)
        d_cam /= norm[:, None]
        return d_cam @ self.R, 1.0 / norm


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at ``center`` looking at ``target`` with world z up."""
    forward = target - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=0)
    return R, -R @ center


def arc_cameras(
    n_views: int, width: int, height: int, fov_deg: float, radius: float, height_above: float,
    arc_deg: float, arc_center_deg: float, height_wobble: float, target: tuple[float, float, float],
) -> list[Camera]:
    """``n_views`` cameras evenly spaced on a horizontal arc (a full orbit when ``arc_deg`` ≥ 360).

    The camera height varies smoothly by ± ``height_wobble`` along the arc so the views are not coplanar
    (a coplanar set of centres makes a weaker SfM problem).
    """
    fx = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    full = arc_deg >= 360.0
    if n_views == 1:
        offsets = np.zeros(1)
    elif full:
        offsets = np.arange(n_views) / n_views * 360.0 - 180.0
    else:
        offsets = np.linspace(-arc_deg / 2, arc_deg / 2, n_views)
    target_v = np.asarray(target, float)
    cameras = []
    for i, off in enumerate(offsets):
        phi = math.radians(arc_center_deg + off)
        phase = 0.0 if n_views == 1 else 2 * math.pi * i / (n_views if full else n_views - 1)
        center = np.array([
            target_v[0] + radius * math.cos(phi),
            target_v[1] + radius * math.sin(phi),
            height_above + height_wobble * math.sin(phase),
        ])
        R, t = look_at(center, target_v)
        cameras.append(Camera(f"{i:04d}.png", width, height, fx, fx, width / 2, height / 2, R, t))
    return cameras


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of a rotation matrix (Shepperd's method)."""
    m = R
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q
