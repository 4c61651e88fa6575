"""Pinhole camera as the rasterizer sees it.

Convention (recorded here, where it is made): `viewmat` is world-to-camera in COLMAP / OpenCV axes,
x right, y down, z forward; a point x_w maps to x_c = R x_w + t with [R | t] the top 3 rows of viewmat.
Pixel (u, v) has its centre at (u + 0.5, v + 0.5), so K's principal point is in the same pixel frame.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


@dataclass(frozen=True)
class Camera:
    viewmat: Tensor  # [4, 4] world-to-camera
    K: Tensor  # [3, 3] pinhole intrinsics
    width: int
    height: int
    near: float = 0.01
    far: float = 1e10

    def __post_init__(self) -> None:
        if tuple(self.viewmat.shape) != (4, 4):
            raise ValueError(f"Camera.viewmat must be [4, 4], got {tuple(self.viewmat.shape)}")
        if tuple(self.K.shape) != (3, 3):
            raise ValueError(f"Camera.K must be [3, 3], got {tuple(self.K.shape)}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"Camera size must be positive, got {self.width}x{self.height}")
        # Projection divides by z, so the near plane has to sit strictly in front of the centre.
        if not (0.0 < float(self.near) < float(self.far)):
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")

    @property
    def center(self) -> Tensor:  # [3] camera centre in world coordinates, −Rᵀ t
        rot, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -(rot.T @ t)

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) as Python floats."""
        K = self.K.detach().double().cpu()
        return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
