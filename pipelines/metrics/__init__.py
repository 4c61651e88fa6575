"""Image-quality metrics."""

from .image import mse, psnr

__all__ = ["mse", "psnr"]
