"""Image metrics on [H, W, C] images in [0, 1]."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def mse(pred: Tensor, target: Tensor) -> Tensor:  # [H, W, C], [H, W, C] -> []
    """Mean squared error over all pixels and channels."""
    if pred.shape != target.shape:
        raise ValueError(f"shapes differ: {list(pred.shape)} vs {list(target.shape)}")
    return ((pred - target) ** 2).mean()


def psnr(pred: Tensor, target: Tensor, data_range: float = 1.0) -> float:
    """PSNR = 10 log10(data_range² / MSE) in dB (inf for identical images)."""
    with torch.no_grad():
        err = float(mse(pred.double(), target.double()))
    if err == 0.0:
        return math.inf
    return 10.0 * math.log10(data_range * data_range / err)


def affine_color_fit(pred: Tensor, target: Tensor) -> Tensor:
    """``pred`` after the per-image affine colour map (a 3×3 matrix and an offset) that brings it closest
    to ``target`` in least squares: what a camera's exposure and white balance could explain."""
    if pred.shape != target.shape or pred.shape[-1] != 3:
        raise ValueError(f"need two [H, W, 3] images of one shape: {list(pred.shape)} vs {list(target.shape)}")
    x = pred.reshape(-1, 3).double()
    design = torch.cat([x, torch.ones_like(x[:, :1])], dim=1)  # [N, 4]
    solution = torch.linalg.lstsq(design, target.reshape(-1, 3).double()).solution  # [4, 3]
    return (design @ solution).reshape(pred.shape)  # float64: no rounding to undo the fit's gain


def psnr_affine(pred: Tensor, target: Tensor) -> float:
    """PSNR after ``affine_color_fit``: the fit that colour differences alone between the photos cannot
    explain (the SPEC's per-view appearance metric)."""
    with torch.no_grad():
        return psnr(affine_color_fit(pred, target), target)
