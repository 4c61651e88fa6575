"""Camera rays of pixels; the order in which training draws views (whole views, or ray batches across them).

A ray is o + t·d with d = R⁻¹ K⁻¹ [u, v, 1]ᵀ *not* normalised: its camera-space z component is 1, so the
ray parameter t is the z-depth, the same depth the rasterizer reports. Pixel (u, v) is sampled at its
centre (u + 0.5, v + 0.5), the rasterizer's convention (`pipelines.raster.camera`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..raster.camera import Camera


def pixel_directions(camera: Camera, u: Tensor, v: Tensor) -> Tensor:  # u, v [...] -> [..., 3]
    """World directions, camera z = 1, of the rays through pixel positions (u, v) (centres at +0.5), in the
    dtype of ``u``."""
    fx, fy, cx, cy = camera.intrinsics
    local = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], dim=-1)
    return local @ camera.viewmat[:3, :3].to(local.dtype)  # Rᵀ x as a row product


def pixel_rays(camera: Camera, pixels: Tensor) -> tuple[Tensor, Tensor]:
    """Origins and directions [P, 3] (camera z = 1) of the rays through ``pixels`` [P, 2] (x, y)."""
    dirs = pixel_directions(camera, pixels[:, 0], pixels[:, 1])
    return camera.center.to(dirs.dtype).expand_as(dirs), dirs


def image_pixels(width: int, height: int, device: torch.device | str = "cpu") -> Tensor:
    """Every pixel centre of a width × height image, row-major, [H·W, 2] (x, y)."""
    ys, xs = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1).float() + 0.5


class RaySampler:
    """``batch`` pixels drawn uniformly, with replacement, from all pixels of the given views (NeRF batches
    rays across the training images). Its generator is saved in checkpoints, so a resumed run draws the
    same batches as the run that was never stopped."""

    def __init__(self, views: list[int], sizes: list[tuple[int, int]], batch: int, seed: int):
        self.views = torch.tensor(views, dtype=torch.int64)
        counts = torch.tensor([w * h for w, h in sizes], dtype=torch.int64)
        self.widths = torch.tensor([w for w, _ in sizes], dtype=torch.int64)
        self.offsets = torch.cumsum(counts, 0) - counts
        self.total = int(counts.sum())
        self.batch = int(batch)
        self.generator = torch.Generator().manual_seed(seed)

    def next(self) -> tuple[Tensor, Tensor]:
        """(view index [B] into the dataset, integer pixel (x, y) [B, 2]), sorted by view."""
        flat = torch.randint(0, self.total, (self.batch,), generator=self.generator).sort().values
        slot = torch.searchsorted(self.offsets, flat, right=True) - 1
        local = flat - self.offsets[slot]
        width = self.widths[slot]
        return self.views[slot], torch.stack([local % width, local // width], dim=-1)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])


class ViewSampler:
    """Training views in shuffled passes (a fresh permutation whenever the pass is used up), for models that
    render one whole view per step (3DGS's order)."""

    def __init__(self, indices: list[int], seed: int):
        self.indices = torch.tensor(indices, dtype=torch.int64)
        self.generator = torch.Generator().manual_seed(seed)
        self.queue: list[int] = []

    def next(self) -> int:
        if not self.queue:
            self.queue = self.indices[torch.randperm(len(self.indices), generator=self.generator)].tolist()
        return self.queue.pop(0)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state(), "queue": torch.tensor(self.queue, dtype=torch.int64)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])
        self.queue = state["queue"].tolist()
