"""Training losses as pure functions of tensors."""

from .frequency import band_energy, fft_split, frequency_loss, frequency_masks
from .hazelines import haze_line_loss
from .medium import total_variation
from .microflake import microflake_consistency
from .photometric import l1, photometric_loss, ssim

__all__ = [
    "band_energy",
    "fft_split",
    "frequency_loss",
    "frequency_masks",
    "haze_line_loss",
    "l1",
    "microflake_consistency",
    "photometric_loss",
    "ssim",
    "total_variation",
]
