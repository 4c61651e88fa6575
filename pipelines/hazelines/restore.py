"""The haze-lines estimates by medium: the airlight, the transmission, and ``dehaze_image`` (airlight,
transmission and the restored image in one call). Fog takes airlight.py and transmission.py as they are;
water takes underwater.py's veiling light and per-channel transmission."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..common.media import MEDIA
from .airlight import check_image, haze_line_airlight
from .transmission import T_MIN, check_inputs, haze_line_transmission, restore
from .underwater import estimate_veiling_light, restore_underwater


@dataclass(frozen=True)
class DehazeResult:
    airlight: np.ndarray  # [3] in [0, 1] (water: the veiling light)
    transmission: np.ndarray  # [H, W, 3] float32 in [t_min, 1]; fog: the same in every channel
    restored: np.ndarray  # [H, W, 3] float32 in [0, 1], J = (I − A (1 − t)) / t
    medium: str
    beta_ratios: tuple[float, float] | None = None  # water: (β_R/β_B, β_G/β_B) chosen
    water_type: str | None = None  # water: the Jerlov type of those ratios
    stats: dict[str, Any] = field(default_factory=dict)  # timings, haze-lines used, grey-world scores


def estimate_airlight(image: np.ndarray, medium: str = "fog") -> np.ndarray:
    """Airlight [3] in [0, 1] of a hazy image [H, W, 3] (float in [0, 1]).

    fog: the haze-line Hough vote (``airlight.haze_line_airlight``). water: the veiling light, the median
    colour of the open water (``underwater.estimate_veiling_light``); underwater the scene is often brighter
    than the veiling light in green and blue, which breaks the Hough vote's brightness constraint.
    """
    image = check_image(image)
    if medium == "water":
        return estimate_veiling_light(image)
    if medium != "fog":
        raise ValueError(f"medium must be 'fog' or 'water', got {medium!r}")
    return haze_line_airlight(image)


def estimate_transmission(
    image: np.ndarray,  # [H, W, 3] float in [0, 1]
    airlight: np.ndarray,  # [3]
    medium: str = "fog",
    t_min: float = T_MIN,
) -> np.ndarray:
    """Per-channel transmission [H, W, 3] float32 in [t_min, 1].

    fog: one haze-line transmission for all three channels. water: t_c = t_B^{β_c/β_B} with the
    attenuation ratios chosen as in ``underwater.restore_underwater``.
    """
    if medium not in MEDIA:
        raise ValueError(f"medium must be one of {MEDIA}, got {medium!r}")
    image, airlight = check_inputs(image, airlight, t_min)
    if medium == "water":
        return restore_underwater(image, airlight, t_min).transmission
    t = haze_line_transmission(image, airlight, t_min).transmission
    return np.repeat(t[:, :, None], 3, axis=2).astype(np.float32)


def dehaze_image(
    image: np.ndarray,  # [H, W, 3] float in [0, 1]
    medium: str = "fog",
    airlight: np.ndarray | None = None,  # [3]; estimated when None
    t_min: float = T_MIN,
) -> DehazeResult:
    """Estimate the airlight (unless given) and the transmission, and restore the image."""
    if medium not in MEDIA:
        raise ValueError(f"medium must be one of {MEDIA}, got {medium!r}")
    t0 = time.perf_counter()
    if airlight is None:
        airlight = estimate_airlight(np.asarray(image, dtype=np.float64), medium=medium)
    t1 = time.perf_counter()
    image, airlight = check_inputs(image, airlight, t_min)
    stats: dict[str, Any] = {"airlight_s": round(t1 - t0, 4)}
    if medium == "water":
        water = restore_underwater(image, airlight, t_min)
        stats.update(grey_world=water.grey_world, transmission_s=round(time.perf_counter() - t1, 4))
        return DehazeResult(
            airlight=airlight.copy(), transmission=water.transmission, restored=water.restored, medium=medium,
            beta_ratios=water.beta_ratios, water_type=water.water_type, stats=stats,
        )
    estimate = haze_line_transmission(image, airlight, t_min)
    transmission = np.repeat(estimate.transmission[:, :, None], 3, axis=2).astype(np.float32)
    stats.update(haze_lines_used=estimate.n_lines_used, transmission_s=round(time.perf_counter() - t1, 4))
    return DehazeResult(
        airlight=airlight.copy(), transmission=transmission, restored=restore(image, airlight, transmission),
        medium=medium, stats=stats,
    )
