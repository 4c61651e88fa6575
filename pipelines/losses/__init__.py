"""Training losses as pure functions of tensors."""

from .photometric import l1, photometric_loss, ssim

__all__ = ["l1", "photometric_loss", "ssim"]
