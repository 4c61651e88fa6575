"""CUDA backend: gsplat's `rasterization`, mapped onto RenderOutput.

gsplat is imported lazily (optional dependency `scatter-recon[cuda]`). Settings chosen to match the
twin: eps2d = 0.3 dilation, classic (no antialiasing compensation), pinhole, no SH (colors are given).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .camera import Camera
from .types import DEPTH_ALPHA_EPS, GaussianParams, RenderOutput


def _import_rasterization():
    try:
        from gsplat import rasterization
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            "backend='cuda' needs gsplat: pip install 'scatter-recon[cuda]' (gsplat>=1.4)"
        ) from err
    return rasterization


def rasterize_cuda(
    gaussians: GaussianParams,
    camera: Camera,
    colors: Tensor,  # [N, C]
    *,
    background: Tensor | None,
    tile_size: int,
) -> RenderOutput:
    rasterization = _import_rasterization()
    device = gaussians.means.device
    if device.type != "cuda":
        raise ValueError("the 'cuda' backend needs CUDA tensors")
    num_channels = colors.shape[1]
    render, alphas, info = rasterization(
        gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, colors,
        camera.viewmat.to(device, torch.float32)[None], camera.K.to(device, torch.float32)[None],
        int(camera.width), int(camera.height),
        near_plane=float(camera.near), far_plane=float(camera.far), eps2d=0.3, packed=False,
        tile_size=tile_size, render_mode="RGB+ED", rasterize_mode="classic", sh_degree=None,
    )
    color = render[0, ..., :num_channels]
    alpha = alphas[0]
    depth = torch.where(alpha > DEPTH_ALPHA_EPS, render[0, ..., num_channels : num_channels + 1],
                        torch.zeros_like(alpha))
    if background is not None:
        color = color + (1 - alpha) * background.to(color)

    radii = info["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 reports (x, y) radii
        radii = radii.max(dim=-1).values
    projected = info["means2d"]  # [1, N, 2], not a leaf
    means2d = projected[0].detach().clone()
    if projected.requires_grad:
        # hand dL/d(means2d) to our [N, 2] leaf, as the CPU backends do
        means2d.requires_grad_(True)

        def _collect(grad: Tensor) -> None:
            g = grad[0].detach()
            means2d.grad = g.clone() if means2d.grad is None else means2d.grad + g

        projected.register_hook(_collect)
    return RenderOutput(colors=color, depth=depth, alpha=alpha, means2d=means2d,
                        radii=radii.to(torch.int32))
