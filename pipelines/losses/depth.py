"""Multi-view depth consistency at the SfM anchors (SPEC §3, L_MV), as a pure function of tensors."""

from __future__ import annotations

import torch
from torch import Tensor

HUBER_DELTA = 0.05  # relative depth error where the penalty turns from quadratic to linear (SPEC §3)


def anchor_depth_loss(
    depth: Tensor,  # [H, W, 1] or [H, W] rendered depth D_v of one view (0 where nothing was hit)
    pixels: Tensor,  # [P, 2] the anchors' pixel coordinates (x, y) in that view, (0, 0) = top-left corner
    anchor_depth: Tensor,  # [P] the anchors' view-space depth z_v(x) (constants)
    delta: float = HUBER_DELTA,
) -> Tensor:  # []
    """L_MV for one view: the mean over its anchors of huber((D_v(x) − z_v(x)) / z_v(x); δ),

        huber(r; δ) = r² / 2 if |r| ≤ δ, else δ (|r| − δ / 2),

    with D_v read at the pixel that contains the anchor's track element. Anchors outside the image, behind
    the camera (z ≤ 0) or on a pixel that renders no surface (D = 0: nothing to compare) are left out; the
    gradient reaches the depth only. No anchor left gives a zero connected to the depth's graph.
    """
    if depth.dim() == 3:
        if depth.shape[-1] != 1:
            raise ValueError(f"depth must be [H, W] or [H, W, 1], got {list(depth.shape)}")
        depth = depth[..., 0]
    if depth.dim() != 2:
        raise ValueError(f"depth must be [H, W] or [H, W, 1], got {list(depth.shape)}")
    if pixels.dim() != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels must be [P, 2], got {list(pixels.shape)}")
    if tuple(anchor_depth.shape) != (pixels.shape[0],):
        raise ValueError(f"anchor_depth must be [P] = [{pixels.shape[0]}], got {list(anchor_depth.shape)}")
    if not delta > 0:
        raise ValueError(f"delta must be positive, got {delta}")
    h, w = depth.shape
    pixels, target = pixels.detach(), anchor_depth.detach().to(depth.dtype)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < w) & (pixels[:, 1] >= 0) & (pixels[:, 1] < h) & (target > 0)
    col = pixels[:, 0].floor().long().clamp(0, w - 1)
    row = pixels[:, 1].floor().long().clamp(0, h - 1)
    rendered = depth[row, col]  # [P]
    used = inside & (rendered.detach() > 0)
    relative = (rendered - target) / torch.where(used, target, torch.ones_like(target))
    relative = torch.where(used, relative, torch.zeros_like(relative))
    penalty = torch.nn.functional.huber_loss(relative, torch.zeros_like(relative), reduction="none", delta=delta)
    # torch's Huber is 0.5 r² / δ·(|r| − 0.5 δ), the form above; unused entries hold r = 0 and add 0
    return penalty.sum() / used.sum().clamp_min(1)
