"""Near-uniform directions on the unit sphere, the haze-line bins of the transmission step."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=8)
def fibonacci_sphere(n: int = 1000) -> np.ndarray:
    """[n, 3] unit vectors on a Fibonacci (golden-angle) spiral: deterministic, near-equal areas."""
    assert n >= 2, n
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    ring = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))  # golden angle
    points = np.stack([ring * np.cos(phi), ring * np.sin(phi), z], axis=1)
    points.setflags(write=False)
    return points
