"""`rasterize`: one stateless 3DGS rasterizer with interchangeable backends.

    colors(p) = sum_i T_i alpha_i c_i + T_final(p) background
    depth(p)  = sum_i T_i alpha_i z_i / sum_i T_i alpha_i     (0 where nothing was hit)
    alpha(p)  = 1 - T_final(p)

The per-Gaussian maths (projection, binning, compositing rules) is written out in `torch_ref`, the
plain-torch twin every other backend is tested against.
"""

from __future__ import annotations

import importlib.util
import shutil
from dataclasses import replace

import torch
from torch import Tensor

from . import torch_ref
from .camera import Camera
from .types import DEPTH_ALPHA_EPS, GaussianParams, RenderOutput

# the rasterizer backends (--backend of train, render, eval, bench, run)
BACKENDS = ("auto", "cpu", "torch", "cuda")


def gsplat_available() -> bool:
    return importlib.util.find_spec("gsplat") is not None


def available_backends() -> list[str]:
    """Backends usable in this process ("cpu" needs a C++ compiler, built on first use)."""
    names = ["torch"]
    if shutil.which("c++") or shutil.which("g++"):
        names.append("cpu")
    if torch.cuda.is_available() and gsplat_available():
        names.append("cuda")
    return names


def _resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    if device.type == "cuda" and torch.cuda.is_available() and gsplat_available():
        return "cuda"
    return "cpu"


def _rasterize_twin(
    gaussians: GaussianParams, camera: Camera, colors: Tensor, tile_size: int, track_grad: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    proj = torch_ref.project(
        gaussians.means, gaussians.quats, gaussians.scales, camera.viewmat, camera.intrinsics,
        camera.width, camera.height, camera.near, camera.far,
    )
    means2d = proj.means2d.detach()
    if track_grad:
        # a leaf whose .grad collects dL/d(means2d) while the value flows on unchanged
        means2d = means2d.clone().requires_grad_(True)
        proj = replace(proj, means2d=proj.means2d + (means2d - means2d.detach()))
    color, depth, alpha = torch_ref.composite_tiles(
        proj, gaussians.opacities, colors, camera.width, camera.height, tile_size
    )
    return color, depth, alpha, means2d, proj.radii


def rasterize(
    gaussians: GaussianParams,
    camera: Camera,
    colors: Tensor,  # [N, C], any C >= 1
    *,
    backend: str = "auto",
    background: Tensor | None = None,  # [C], added as T_final * background
    tile_size: int = 16,
) -> RenderOutput:
    """Render `colors` of the Gaussians seen by `camera` (front-to-back alpha compositing, 3DGS rules)."""
    n = gaussians.num
    if colors.dim() != 2 or colors.shape[0] != n or colors.shape[1] < 1:
        raise ValueError(f"colors must be [N={n}, C>=1], got {list(colors.shape)}")
    num_channels = colors.shape[1]
    if background is not None and tuple(background.shape) != (num_channels,):
        raise ValueError(f"background must be [{num_channels}], got {list(background.shape)}")
    if tile_size < 1:
        raise ValueError(f"tile_size must be positive, got {tile_size}")
    name = _resolve_backend(backend, gaussians.means.device)
    inputs = (gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, colors)
    track_grad = torch.is_grad_enabled() and any(t.requires_grad for t in inputs)

    if name == "cuda":
        from .cuda import rasterize_cuda

        return rasterize_cuda(gaussians, camera, colors, background=background, tile_size=tile_size)
    if name == "torch":
        color, depth, alpha, means2d, radii = _rasterize_twin(
            gaussians, camera, colors, tile_size, track_grad
        )
    else:
        from .native import rasterize_native

        if gaussians.means.device.type != "cpu":
            raise ValueError("the 'cpu' backend needs CPU tensors")
        color, depth, alpha, means2d, radii = rasterize_native(
            gaussians, camera, colors, tile_size, track_grad
        )

    hit = alpha > DEPTH_ALPHA_EPS
    depth = torch.where(hit, depth / alpha.clamp_min(DEPTH_ALPHA_EPS), torch.zeros_like(depth))
    if background is not None:
        color = color + (1 - alpha)[..., None] * background.to(color.dtype)
    return RenderOutput(
        colors=color, depth=depth[..., None], alpha=alpha[..., None], means2d=means2d, radii=radii
    )
