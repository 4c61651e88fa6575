"""Scores taken during training: PSNR/SSIM on the test views, the validation loss on held-out training
views, and early stopping on it."""

from __future__ import annotations

import functools
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from ..io import encoding as encodings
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
    encoded = loss_space("encoded", getattr(images, "encoding", "linear"))  # metrics on the encoded images
    for i in indices:
        rgb = encoded(model.render(cameras[i], sh_degree=degree, backend=cfg.backend).rgb.clamp(0, 1))
        photo = encoded(images[i])
        psnrs.append(psnr(rgb, photo))
        if min(rgb.shape[:2]) >= 11:  # SSIM needs a whole 11×11 window
            ssims.append(float(ssim(rgb, photo)))
    return {"test_psnr": float(np.mean(psnrs)), "test_ssim": float(np.mean(ssims)) if ssims else None}


def loss_space(photo_space: str, encoding: str) -> Callable[[Tensor], Tensor]:
    """The map render and photo both go through before the photometric loss (``--photo-space``, SPEC §1a):
    the photos' transfer curve for ``encoded`` (the identity for photos stored in linear light), else the
    identity (linear light). ``loss_space("encoded", ...)`` is also how every metric sees an image."""
    if photo_space == "encoded" and encoding != "linear":
        return functools.partial(encodings.encode, encoding=encoding)
    return _identity


def _identity(x: Tensor) -> Tensor:
    return x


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
    space = loss_space(cfg.photo_space, getattr(images, "encoding", "linear"))
    losses = [float(photometric_loss(space(model.render(cameras[i], sh_degree=degree, backend=cfg.backend).rgb),
                                     space(images[i]))[0]) for i in indices]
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
