"""Gaussian rasterization: `rasterize(gaussians, camera, colors)` with CPU (native), torch and CUDA backends."""

from .api import available_backends, rasterize
from .camera import Camera
from .types import GaussianParams, RenderOutput

__all__ = ["Camera", "GaussianParams", "RenderOutput", "available_backends", "rasterize"]
