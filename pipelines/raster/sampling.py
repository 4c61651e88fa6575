"""Reading images at sub-pixel positions given in COLMAP's pixel convention."""

from __future__ import annotations

import torch
from torch import Tensor


def bilinear_taps(
    pixels: Tensor,  # [P, 2] (x, y) COLMAP pixel coordinates: (0, 0) is the top-left corner, centres at +0.5
    height: int,
    width: int,
) -> tuple[Tensor, Tensor]:  # ([P, 4] flat pixel indices, [P, 4] weights)
    """The four pixels around each position and their bilinear weights (clamped at the border), so that
    positions read again and again (SfM track elements) cost one gather."""
    if pixels.dim() != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels must be [P, 2], got {list(pixels.shape)}")
    h, w = int(height), int(width)
    x = (pixels[:, 0] - 0.5).clamp(0, w - 1)
    y = (pixels[:, 1] - 0.5).clamp(0, h - 1)
    x0 = x.floor().clamp(max=max(w - 2, 0)).long()
    y0 = y.floor().clamp(max=max(h - 2, 0)).long()
    x1 = (x0 + 1).clamp(max=w - 1)
    y1 = (y0 + 1).clamp(max=h - 1)
    fx = x - x0.to(x.dtype)
    fy = y - y0.to(y.dtype)
    index = torch.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], dim=-1)
    weights = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=-1)
    return index, weights


def gather_taps(image: Tensor, index: Tensor, weights: Tensor) -> Tensor:  # [H, W, C], [P, 4], [P, 4] -> [P, C]
    """Σ_k weights_k · image[index_k], differentiable in ``image``."""
    c = image.shape[-1]
    values = image.reshape(-1, c).index_select(0, index.reshape(-1)).view(*index.shape, c)
    return (weights.to(image.dtype)[..., None] * values).sum(-2)


def sample_bilinear(
    image: Tensor,  # [H, W, C]
    pixels: Tensor,  # [P, 2] (x, y) COLMAP pixel coordinates
) -> Tensor:  # [P, C]
    """Bilinear interpolation between pixel centres (clamped at the border), differentiable in ``image``."""
    if image.dim() != 3:
        raise ValueError(f"sample_bilinear needs image [H, W, C], got {list(image.shape)}")
    index, weights = bilinear_taps(pixels.to(image.dtype), image.shape[0], image.shape[1])
    return gather_taps(image, index, weights)
