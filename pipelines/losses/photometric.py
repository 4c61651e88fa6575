"""Photometric losses between a render and a photo, images [H, W, C] in [0, 1]."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01**2  # (K1 · data_range)², data_range = 1
SSIM_C2 = 0.03**2  # (K2 · data_range)²
SSIM_LAMBDA = 0.2  # weight of the D-SSIM term in the 3DGS photometric loss


def _check_pair(pred: Tensor, target: Tensor) -> None:
    if pred.shape != target.shape or pred.dim() != 3:
        raise ValueError(f"images must both be [H, W, C], got {list(pred.shape)} and {list(target.shape)}")


def l1(pred: Tensor, target: Tensor) -> Tensor:  # [H, W, C], [H, W, C] -> []
    """Mean absolute error: L1 = 1/(H·W·C) Σ_p,c |pred(p, c) − target(p, c)|."""
    _check_pair(pred, target)
    return (pred - target).abs().mean()


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype) -> Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    w = torch.exp(-(x * x) / (2 * sigma * sigma))
    return (w / w.sum()).to(dtype)


def ssim(pred: Tensor, target: Tensor, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> Tensor:
    """Mean structural similarity (Wang et al. 2004) with a Gaussian window, data range 1.

    With μ, σ², σ_xy the Gaussian-weighted (window × window, std ``sigma``, weights summing to 1) local
    means, variances and covariance of x = pred and y = target, per channel:

        SSIM(p) = (2 μ_x μ_y + C1)(2 σ_xy + C2) / ((μ_x² + μ_y² + C1)(σ_x² + σ_y² + C2)),
        C1 = 0.01², C2 = 0.03²,

    averaged over channels and over the pixels whose whole window lies inside the image ("valid"
    filtering). This equals skimage's ``structural_similarity(gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1)``, which also crops (window − 1)/2 pixels at each border.
    Images must be at least ``window`` pixels on each side.
    """
    _check_pair(pred, target)
    h, w, c = pred.shape
    if h < window or w < window:
        raise ValueError(f"SSIM needs images of at least {window}×{window} pixels, got {w}×{h}")
    g = _gaussian_window(window, sigma, pred.dtype).to(pred.device)
    # [1, C, H, W] planes, filtered separably (rows then columns), one group per channel
    x = pred.permute(2, 0, 1)[None]
    y = target.permute(2, 0, 1)[None]
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # [1, 5C, H, W]
    k_row = g.view(1, 1, 1, window).expand(5 * c, 1, 1, window)
    k_col = g.view(1, 1, window, 1).expand(5 * c, 1, window, 1)
    filtered = F.conv2d(F.conv2d(stack, k_row, groups=5 * c), k_col, groups=5 * c)
    mu_x, mu_y, e_xx, e_yy, e_xy = filtered.split(c, dim=1)
    var_x = e_xx - mu_x * mu_x
    var_y = e_yy - mu_y * mu_y
    cov_xy = e_xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * cov_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (var_x + var_y + SSIM_C2)
    return (num / den).mean()


def photometric_loss(pred: Tensor, target: Tensor, ssim_lambda: float = SSIM_LAMBDA) -> tuple[Tensor, Tensor, Tensor]:
    """L = (1 − λ) · L1(pred, target) + λ · (1 − SSIM(pred, target)), λ = 0.2.

    Returns (L, L1, SSIM) so that the caller can log the parts.
    """
    l1_value = l1(pred, target)
    ssim_value = ssim(pred, target)
    return (1 - ssim_lambda) * l1_value + ssim_lambda * (1 - ssim_value), l1_value, ssim_value

