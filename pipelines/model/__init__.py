"""Trainable scene models (`--model`): Gaussians, their density control, and the registry."""

from .registry import MODELS, GaussianLearningRates, GaussianSplatModel, Model, Render, camera_from_view
from .strategy import DensifyConfig, DensityStrategy

__all__ = [
    "MODELS", "DensifyConfig", "DensityStrategy", "GaussianLearningRates", "GaussianSplatModel", "Model",
    "Render", "camera_from_view",
]
