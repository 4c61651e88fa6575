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
