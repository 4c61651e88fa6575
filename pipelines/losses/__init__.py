"""Training losses as pure functions of tensors."""

from .medium import total_variation
from .photometric import l1, photometric_loss, ssim

__all__ = ["l1", "photometric_loss", "ssim", "total_variation"]
