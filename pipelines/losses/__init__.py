"""Training losses as pure functions of tensors."""

from .depth import anchor_depth_loss
from .frequency import band_energy, fft_split, frequency_loss, frequency_masks
from .hazelines import haze_line_loss, haze_line_loss_paper, shared_clean_colour
from .medium import total_variation
from .microflake import microflake_consistency
from .photometric import l1, photometric_loss, ssim

__all__ = [
    "anchor_depth_loss",
    "band_energy",
    "fft_split",
    "frequency_loss",
    "frequency_masks",
    "haze_line_loss",
    "haze_line_loss_paper",
    "l1",
    "microflake_consistency",
    "photometric_loss",
    "shared_clean_colour",
    "ssim",
    "total_variation",
]
