"""Image-quality and multi-view consistency metrics."""

from .consistency import backproject, color_variance, delta_psnr, depth_variance
from .image import mse, psnr

__all__ = ["backproject", "color_variance", "delta_psnr", "depth_variance", "mse", "psnr"]
