"""``dehaze_image``: airlight, transmission and the restored image in one call."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .airlight import estimate_airlight
from .transmission import MEDIA, T_MIN, check_inputs, haze_line_transmission, restore


@dataclass(frozen=True)
class DehazeResult:
    airlight: np.ndarray  # [3] in [0, 1] (water: the veiling light)
    transmission: np.ndarray  # [H, W, 3] float32 in [t_min, 1]; fog: the same in every channel
    restored: np.ndarray  # [H, W, 3] float32 in [0, 1], J = (I − A (1 − t)) / t
    medium: str
    beta_ratios: tuple[float, float] | None = None  # water: (β_R/β_B, β_G/β_B) chosen
    water_type: str | None = None  # water: the Jerlov type of those ratios
    stats: dict[str, Any] = field(default_factory=dict)  # timings, haze-lines used, grey-world scores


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
        from .underwater import restore_underwater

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
