"""Reading images at sub-pixel positions given in COLMAP's pixel convention."""

from __future__ import annotations

import torch
from torch import Tensor


def sample_bilinear(
    image: Tensor,  # [H, W, C]
    pixels: Tensor,  # [P, 2] (x, y) COLMAP pixel coordinates: (0, 0) is the top-left corner, centres at +0.5
) -> Tensor:  # [P, C]
    """Bilinear interpolation between pixel centres (clamped at the border), differentiable in ``image``."""
    if image.dim() != 3 or pixels.dim() != 2 or pixels.shape[1] != 2:
        raise ValueError(f"sample_bilinear needs image [H, W, C] and pixels [P, 2], got {list(image.shape)} "
                         f"and {list(pixels.shape)}")
    h, w, c = image.shape
    x = (pixels[:, 0].to(image.dtype) - 0.5).clamp(0, w - 1)
    y = (pixels[:, 1].to(image.dtype) - 0.5).clamp(0, h - 1)
    x0 = x.floor().clamp(max=max(w - 2, 0)).long()
    y0 = y.floor().clamp(max=max(h - 2, 0)).long()
    x1 = (x0 + 1).clamp(max=w - 1)
    y1 = (y0 + 1).clamp(max=h - 1)
    fx = (x - x0.to(x.dtype))[:, None]
    fy = (y - y0.to(y.dtype))[:, None]
    flat = image.reshape(-1, c)
    top = flat[y0 * w + x0] * (1 - fx) + flat[y0 * w + x1] * fx
    bottom = flat[y1 * w + x0] * (1 - fx) + flat[y1 * w + x1] * fx
    return top * (1 - fy) + bottom * fy
