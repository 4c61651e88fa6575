"""Transmission from haze-lines (Berman, Treibitz & Avidan, "Non-local image dehazing", CVPR 2016).

Around the airlight A every pixel is I − A = t (J − A): its direction is that of J − A and its distance
r = ‖I − A‖ shrinks with t. Pixels are grouped into haze-lines by direction (nearest of N_HAZE_LINES
near-uniform directions on the sphere, a KD-tree query) and, assuming each haze-line holds a haze-free
pixel, t̃ = r / r_max of its line. A pixel can be no hazier than its own colour allows (J ≥ 0), so
t ≥ t_LB = 1 − min_c(I_c / A_c); then t = max(t̃, t_LB) is smoothed by weighted least squares (wls.py),
trusting lines with many pixels (min(1, n / 50)) whose radii spread (min(1, 3 max(0.001, s / s_max − 0.1)),
s the std of the radii on the line) and following the edges of the image. The result is clamped to
[t_min, 1].

The underwater variant (underwater.py) runs the same estimate on "compensated" distances
sign(d_c) |d_c|^{p_c}, p_c = β_B / β_c, in which the three channels share the blue transmission.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sphere import fibonacci_sphere
from .wls import LAMBDA, wls_smooth

N_HAZE_LINES = 1000
T_MIN = 0.1
FULL_COUNT = 50  # a haze-line with this many pixels is fully trusted


@dataclass(frozen=True)
class HazeLineEstimate:
    transmission: np.ndarray  # [H, W] smoothed, in [t_min, 1]
    initial: np.ndarray  # [H, W] max(t̃, t_LB) before smoothing
    lower_bound: np.ndarray  # [H, W] t_LB
    reliability: np.ndarray  # [H, W] WLS data weight
    labels: np.ndarray  # [H, W] haze-line of each pixel
    n_lines_used: int  # haze-lines holding at least one pixel


def haze_line_transmission(
    image: np.ndarray,  # [H, W, 3]
    airlight: np.ndarray,  # [3]
    t_min: float = T_MIN,
    exponents: tuple[float, float, float] = (1.0, 1.0, 1.0),  # p_c of the compensated distances
    n_lines: int = N_HAZE_LINES,
    lam: float = LAMBDA,
) -> HazeLineEstimate:
    """The haze-line transmission of the module docstring (of the blue channel when exponents ≠ 1)."""
    from scipy.spatial import cKDTree

    h, w, _ = image.shape
    p = np.asarray(exponents, dtype=np.float64)
    offset = (image - airlight).reshape(-1, 3)
    compensated = np.sign(offset) * np.abs(offset) ** p
    radius = np.linalg.norm(compensated, axis=1)
    direction = compensated / np.maximum(radius, 1e-12)[:, None]
    labels = cKDTree(fibonacci_sphere(n_lines)).query(direction)[1]

    count = np.bincount(labels, minlength=n_lines).astype(np.float64)
    r_max = np.zeros(n_lines)
    np.maximum.at(r_max, labels, radius)
    mean = np.bincount(labels, weights=radius, minlength=n_lines) / np.maximum(count, 1)
    mean_sq = np.bincount(labels, weights=radius**2, minlength=n_lines) / np.maximum(count, 1)
    spread = np.sqrt(np.maximum(mean_sq - mean**2, 0.0))

    t_line = np.clip(radius / np.maximum(r_max[labels], 1e-12), t_min, 1.0)
    bound = lower_bound(image, airlight, p).reshape(-1)
    initial = np.maximum(t_line, bound)
    reliability = np.minimum(1.0, count[labels] / FULL_COUNT) * np.minimum(
        1.0, 3.0 * np.maximum(0.001, spread[labels] / max(float(spread.max()), 1e-12) - 0.1)
    )
    smoothed = wls_smooth(initial.reshape(h, w), reliability.reshape(h, w), image, lam=lam)
    return HazeLineEstimate(
        transmission=np.clip(smoothed, t_min, 1.0),
        initial=initial.reshape(h, w),
        lower_bound=bound.reshape(h, w),
        reliability=reliability.reshape(h, w),
        labels=labels.reshape(h, w),
        n_lines_used=int((count > 0).sum()),
    )


def lower_bound(image: np.ndarray, airlight: np.ndarray, exponents=(1.0, 1.0, 1.0)) -> np.ndarray:
    """[H, W] lowest transmission that keeps J ≥ 0: t_c ≥ 1 − I_c / A_c in every channel.

    In the compensated (blue) transmission t = t_c^{p_c} this is max_c (1 − I_c / A_c)^{p_c}; with all
    p_c = 1 it is 1 − min_c(I_c / A_c).
    """
    per_channel = np.clip(1.0 - image / np.maximum(airlight, 1e-6), 0.0, 1.0)
    return (per_channel ** np.asarray(exponents, dtype=np.float64)).max(axis=2)


def restore(image: np.ndarray, airlight: np.ndarray, transmission: np.ndarray) -> np.ndarray:
    """J = (I − A (1 − t)) / t per channel, clipped to [0, 1]; transmission [H, W, 3]."""
    restored = (image - airlight * (1.0 - transmission)) / transmission
    return np.clip(restored, 0.0, 1.0).astype(np.float32)


def check_inputs(image: np.ndarray, airlight: np.ndarray, t_min: float) -> tuple[np.ndarray, np.ndarray]:
    image = np.asarray(image)
    assert image.ndim == 3 and image.shape[2] == 3, f"expected an [H, W, 3] image, got {image.shape}"
    assert np.issubdtype(image.dtype, np.floating), f"expected a float image in [0, 1], got {image.dtype}"
    airlight = np.asarray(airlight, dtype=np.float64).reshape(-1)
    assert airlight.shape == (3,), f"expected an airlight of 3 values, got {airlight.shape}"
    assert 0.0 < t_min < 1.0, f"t_min must be in (0, 1), got {t_min}"
    return np.clip(image.astype(np.float64), 0.0, 1.0), np.clip(airlight, 1e-3, 1.0)
