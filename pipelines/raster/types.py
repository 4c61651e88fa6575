"""The rasterizer's inputs and outputs (shared by every backend)."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

# alpha is 0 exactly or at least 1/255, so any cut below that separates "hit" from "empty"
DEPTH_ALPHA_EPS = 1e-6


@dataclass(frozen=True)
class GaussianParams:
    means: Tensor  # [N, 3] world space
    quats: Tensor  # [N, 4] (w, x, y, z), normalised inside the rasterizer
    scales: Tensor  # [N, 3] activated (positive)
    opacities: Tensor  # [N] activated, in (0, 1)

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expected = {"means": (n, 3), "quats": (n, 4), "scales": (n, 3), "opacities": (n,)}
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"GaussianParams.{name} must be {list(shape)}, got {list(got)}")

    @property
    def num(self) -> int:
        return self.means.shape[0]


@dataclass(frozen=True)
class RenderOutput:
    colors: Tensor  # [H, W, C]
    depth: Tensor  # [H, W, 1] expected view-space depth, 0 where alpha is 0
    alpha: Tensor  # [H, W, 1] 1 - final transmittance
    means2d: Tensor  # [N, 2] projected centres (px); its .grad is dL/d(means2d) after backward
    radii: Tensor  # [N] int32 pixel radius of the 3-sigma box, 0 for culled Gaussians
