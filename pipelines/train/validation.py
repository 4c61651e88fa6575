"""Scores taken during training: PSNR/SSIM on the test views, the validation loss on held-out training
views, and early stopping on it."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..losses import photometric_loss, ssim
from ..metrics import psnr
from .config import TrainConfig, sh_degree_at


@torch.no_grad()
def evaluate(model, cameras, images, indices: list[int], cfg: TrainConfig, step: int) -> dict[str, float]:
    """Mean PSNR and SSIM over the held-out views at ``step``'s SH degree (renders clamped to [0, 1])."""
    if not indices:
        return {"test_psnr": None, "test_ssim": None}
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    psnrs, ssims = [], []
    for i in indices:
        rgb = model.render(cameras[i], sh_degree=degree, backend=cfg.backend).rgb.clamp(0, 1)
        psnrs.append(psnr(rgb, images[i]))
        if min(rgb.shape[:2]) >= 11:  # SSIM needs a whole 11×11 window
            ssims.append(float(ssim(rgb, images[i])))
    return {"test_psnr": float(np.mean(psnrs)), "test_ssim": float(np.mean(ssims)) if ssims else None}


def validation_views(train_idx: list[int], count: int) -> list[int]:
    """``count`` training views spread evenly over the (name-sorted) training split, held out for validation."""
    n = len(train_idx)
    if count <= 0 or n == 0:
        return []
    picks = sorted({min(n - 1, int((k + 0.5) * n / count)) for k in range(count)})
    return [train_idx[p] for p in picks]


@torch.no_grad()
def validation_loss(model, cameras, images, indices: list[int], cfg: TrainConfig, step: int) -> float:
    """Mean photometric loss (the training loss without the model's extra terms) over ``indices``."""
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    losses = [float(photometric_loss(model.render(cameras[i], sh_degree=degree, backend=cfg.backend).rgb,
                                     images[i])[0]) for i in indices]
    return float(np.mean(losses))


def early_stop_update(state: dict[str, Any], value: float, step: int, cfg: TrainConfig) -> bool:
    """Record a validation loss; True when training should stop. Checks during density control (whose
    opacity resets raise the loss on purpose) update the best value but never count against patience."""
    densifying = cfg.densify.enabled and step < cfg.densify.refine_stop
    if state["best"] is None or value < state["best"] * (1 - 1e-4):
        state.update(best=value, best_step=step, bad=0)
        return False
    if densifying:
        return False
    state["bad"] += 1
    return state["bad"] >= cfg.patience
