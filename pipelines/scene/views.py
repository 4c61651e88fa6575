"""A dataset's views on the training device: rasterizer cameras, and the photos as tensors read on demand."""

from __future__ import annotations

import numpy as np
import torch

from ..raster.camera import Camera


def camera_from_view(view, device: torch.device | str = "cpu") -> Camera:
    """The rasterizer camera of a dataset `View` (COLMAP world-to-camera, OpenCV axes)."""
    return Camera(
        viewmat=torch.tensor(np.asarray(view.cam_from_world), dtype=torch.float32, device=device),
        K=torch.tensor(np.asarray(view.K), dtype=torch.float32, device=device),
        width=int(view.width),
        height=int(view.height),
    )


class DeviceImages:
    """The dataset's photos as float32 tensors on the training device, read when a step needs them (the
    dataset's LazyImages decides what stays in memory on the host). On CUDA the 8-bit pixels of the photos used
    so far also stay on the GPU, least recently used first out, within ``cache_bytes``: a step then uploads
    nothing, and the conversion to float happens there (the same numbers: one correctly rounded division, or
    the same decode table's lookup for sRGB photos)."""

    def __init__(self, images, device: torch.device, cache_bytes: int = 0, keep_on_device: bool | None = None):
        self.images, self.device = images, device
        keep = device.type == "cuda" if keep_on_device is None else keep_on_device
        self.cache_bytes = int(cache_bytes) if keep else 0
        self._held = 0
        self._on_device: dict[int, torch.Tensor] = {}  # insertion order = least recently used first
        self._table: torch.Tensor | None = None  # the images' 8-bit decode table on the device

    def __len__(self) -> int:
        return len(self.images)

    @property
    def encoding(self) -> str:
        """The photos' encoding (SPEC §1a); the tensors handed out are already decoded to linear light."""
        return getattr(self.images, "encoding", "linear")

    def __getitem__(self, i: int) -> torch.Tensor:
        if not self.cache_bytes:
            return torch.from_numpy(np.ascontiguousarray(self.images[i])).to(self.device)
        pixels = self._on_device.pop(i, None)
        if pixels is None:
            pixels = torch.from_numpy(np.ascontiguousarray(self.images.raw(i))).to(self.device)
            self._held += pixels.nbytes
            while self._held > self.cache_bytes and self._on_device:
                self._held -= self._on_device.pop(next(iter(self._on_device))).nbytes
        if pixels.nbytes <= self.cache_bytes:
            self._on_device[i] = pixels
        else:
            self._held -= pixels.nbytes
        if self.encoding != "linear":  # decoded to linear light by the same table
            if self._table is None:
                self._table = torch.from_numpy(self.images.table).to(self.device)
            return self._table[pixels.long()]
        return pixels.float() / 255.0

    def pixels(self, i: int, xy: torch.Tensor) -> torch.Tensor:
        """Photo ``i``'s colours [P, 3] at integer pixels ``xy`` [P, 2] (x, y), on the device."""
        xy = xy.cpu().numpy()
        return torch.from_numpy(self.images.pixels(i, xy[:, 1], xy[:, 0])).to(self.device)

    def at(self, views: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """The photos' colours [B, 3] at integer ``pixels`` [B, 2] (x, y) of ``views`` [B]."""
        out = torch.empty(views.shape[0], 3, dtype=torch.float32, device=self.device)
        for v in views.unique().tolist():
            rows = (views == v).nonzero()[:, 0]
            out[rows.to(out.device)] = self.pixels(v, pixels[rows])
        return out


def view_pose(view) -> tuple[np.ndarray, float]:
    """(camera-to-world [4, 4] in OpenCV axes, vertical field of view in radians) of a dataset `View`: what a
    viewer's camera is given as, and what `camera_from_pose` takes back."""
    c2w = np.linalg.inv(np.asarray(view.cam_from_world, dtype=np.float64))
    return c2w, float(2 * np.arctan2(view.height / 2, float(np.asarray(view.K)[1, 1])))


def camera_from_pose(c2w: np.ndarray, fov_y: float, width: int, height: int,
                     device: torch.device | str = "cpu") -> Camera:
    """A pinhole camera from a camera-to-world pose (OpenCV axes, as a viewer's camera) and a vertical field
    of view: square pixels, the principal point at the image centre."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
        raise ValueError(f"camera_from_pose needs a finite [4, 4] pose, got shape {c2w.shape}")
    if not 0 < fov_y < np.pi:
        raise ValueError(f"vertical field of view must be in (0, pi), got {fov_y}")
    focal = 0.5 * height / np.tan(0.5 * fov_y)
    K = np.array([[focal, 0.0, 0.5 * width], [0.0, focal, 0.5 * height], [0.0, 0.0, 1.0]])
    return Camera(viewmat=torch.tensor(np.linalg.inv(c2w), dtype=torch.float32, device=device),
                  K=torch.tensor(K, dtype=torch.float32, device=device), width=int(width), height=int(height))
