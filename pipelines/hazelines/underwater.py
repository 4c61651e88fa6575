"""Underwater colour restoration with haze-lines (Berman, Treibitz & Avidan, TPAMI 2020).

Water attenuates each channel with its own coefficient, so t_c = t_B^{β_c/β_B} (β_B of blue). Raising
each distance from the veiling light B to p_c = β_B/β_c,

    sign(I_c − B_c) |I_c − B_c|^{p_c} = t_B · sign(J_c − B_c) |J_c − B_c|^{p_c},

gives one transmission t_B for all three channels, so the haze-line estimate of transmission.py applies
to the compensated distances. The ratios are unknown: each pair (β_R/β_B, β_G/β_B) of WATER_TYPES is
tried and the one whose restored image best meets the grey-world assumption is kept, the criterion of
the authors' released code: the smallest standard deviation across channels of the mean restored colour
over the pixels that are not open water, among the pairs that leave the red transmission on objects at
least 0.1 above that of open water (the margin halves until some pair qualifies).

The veiling light is the per-channel median of the largest textureless region (open water), found from
the gradient magnitude of the smoothed image; without such a region, of the smoothest 1 % of pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .airlight import shrink
from .transmission import T_MIN, haze_line_transmission, restore

# (β_B/β_R, β_B/β_G) at the cameras' peak sensitivities for Jerlov water types I, IA, IB, II, III, 1C,
# 3C, 5C (the "peak" set of Berman et al.'s released code).
WATER_TYPES = (
    ("I", 0.1118, 0.4566),
    ("IA", 0.1452, 0.5499),
    ("IB", 0.1745, 0.6341),
    ("II", 0.2773, 0.7937),
    ("III", 0.4051, 0.9539),
    ("1C", 0.4642, 1.0930),
    ("3C", 0.6515, 1.1244),
    ("5C", 1.0000, 1.2725),
)
RED_MARGIN = 0.1
MIN_WATER_FRACTION = 0.01  # a textureless region smaller than this is not taken for open water
SEARCH_SIDE = 240  # longest side of the copy on which the water types are compared
TEXTURE_SIDE = 256  # ... and of the one in which open water is looked for


@dataclass(frozen=True)
class UnderwaterEstimate:
    transmission: np.ndarray  # [H, W, 3] float32 in [t_min, 1]
    restored: np.ndarray  # [H, W, 3] float32 in [0, 1]
    water_type: str
    beta_ratios: tuple[float, float]  # (β_R/β_B, β_G/β_B) of the chosen type
    grey_world: dict[str, float]  # criterion value per water type tried


def restore_underwater(image: np.ndarray, veil: np.ndarray, t_min: float = T_MIN) -> UnderwaterEstimate:
    """Per-channel transmission and restored image of an underwater photo [H, W, 3] (module docstring).

    The water types are compared on a copy shrunk to SEARCH_SIDE; the chosen one runs at full size.
    """
    small = shrink(image, SEARCH_SIDE)
    water = textureless_region(small)
    objects = ~water if water.any() and not water.all() else np.ones(small.shape[:2], bool)
    trials = []  # (name, p_red, p_green, grey-world deviation, red transmission gap)
    for name, p_red, p_green in WATER_TYPES:
        per_channel = water_type_transmission(small, veil, (p_red, p_green), t_min)
        restored = restore(small, veil, per_channel)
        deviation = float(np.std(restored[objects].mean(axis=0)))
        red = per_channel[..., 0]
        red_gap = float(red[objects].mean() - red[water].mean()) if water.any() else np.inf
        trials.append((name, p_red, p_green, deviation, red_gap))
    margin = RED_MARGIN
    while not any(t[4] >= margin for t in trials) and margin > 1e-4:
        margin /= 2
    allowed = [t for t in trials if t[4] >= margin] or trials
    name, p_red, p_green, _, _ = min(allowed, key=lambda t: t[3])
    per_channel = water_type_transmission(image, veil, (p_red, p_green), t_min)
    return UnderwaterEstimate(
        transmission=per_channel,
        restored=restore(image, veil, per_channel),
        water_type=name,
        beta_ratios=(1.0 / p_red, 1.0 / p_green),
        grey_world={t[0]: round(t[3], 6) for t in trials},
    )


def water_type_transmission(image, veil, ratios: tuple[float, float], t_min: float = T_MIN) -> np.ndarray:
    """[H, W, 3] float32: t_B from the compensated haze-lines, t_c = t_B^{1/p_c}, each floored at t_min."""
    exponents = np.array([ratios[0], ratios[1], 1.0])
    blue = haze_line_transmission(image, veil, t_min, tuple(exponents)).transmission
    return np.clip(blue[:, :, None] ** (1.0 / exponents), t_min, 1.0).astype(np.float32)


def estimate_veiling_light(image: np.ndarray) -> np.ndarray:
    """Veiling light [3]: the median colour of the open water (module docstring)."""
    image = np.asarray(image, dtype=np.float64)
    water = textureless_region(image)
    if not water.any():
        gradient = _gradient(image)  # full size: the smoothest 1 % of the pixels
        water = gradient <= np.quantile(gradient, 0.01)
    return np.clip(np.median(image[water], axis=0), 0.0, 1.0)


def textureless_region(image: np.ndarray) -> np.ndarray:
    """[H, W] bool: the largest connected smooth region, or all False if it is under 1 % of the image.

    Found on a copy shrunk to TEXTURE_SIDE (JPEG noise and fine texture average out) and scaled back.
    """
    import cv2

    full_h, full_w = image.shape[:2]
    image = shrink(image, TEXTURE_SIDE)
    h, w = image.shape[:2]
    gradient = _gradient(image)
    # Smooth relative to the image's own texture, with an absolute cap for images that are all smooth.
    threshold = min(0.5 * float(np.median(gradient)), 0.01)
    smooth = (gradient <= threshold).astype(np.uint8)
    size = max(3, int(round(min(h, w) / 40)) | 1)
    smooth = cv2.morphologyEx(smooth, cv2.MORPH_OPEN, np.ones((size, size), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(smooth, connectivity=4)
    if count <= 1:
        return np.zeros((h, w), bool)
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[largest, cv2.CC_STAT_AREA] < MIN_WATER_FRACTION * h * w:
        return np.zeros((full_h, full_w), bool)
    region = (labels == largest).astype(np.uint8)
    if (h, w) != (full_h, full_w):
        region = cv2.resize(region, (full_w, full_h), interpolation=cv2.INTER_NEAREST)
    return region.astype(bool)


def _gradient(image: np.ndarray) -> np.ndarray:
    import cv2

    grey = cv2.GaussianBlur(np.asarray(image, dtype=np.float32).mean(axis=2), (0, 0), 1.0)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8
    return np.hypot(gx, gy)
