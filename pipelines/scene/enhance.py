"""Contrast and colour enhancement of photos for feature extraction only (murky water, haze).

SIFT keeps a difference-of-Gaussians extremum only above an absolute peak threshold, so a photo whose
luminance spans a tenth of the range (strong attenuation and back-scatter) yields a few dozen keypoints
and structure from motion fails. Calibrate extracts features from enhanced copies; the undistorted images
that training uses are always the original pixels.

Methods (``--enhance``):

- ``wb``: white balance over the whole image set: each channel divided by its 99th percentile over all
  photos (one gain per channel for the set, so that colours stay comparable between views);
- ``clahe``: contrast-limited adaptive histogram equalisation (OpenCV) of the L channel of CIELAB;
- ``dehaze``: the haze-lines restoration of ``scatter-recon dehaze`` (water when the cast is strong);
- ``auto``: per image, from two statistics of its pixels (both recorded in the calibration report):
  ``cast`` = 1 - min/max over channels of the channel's 99th percentile (0: neutral) and
  ``contrast`` = the 1st-99th percentile span of the CIELAB lightness, in [0, 1]. White balance when
  cast > CAST_LIMIT, CLAHE when contrast < CONTRAST_LIMIT, both when both, nothing otherwise.

An image set is "low-contrast" when the median image's contrast is below CONTRAST_LIMIT; calibrate then
uses SIFT settings for low contrast as well (pipelines.calibrate).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

METHODS = ("auto", "none", "wb", "clahe", "dehaze")
# A strong colour cast: the weakest channel's bright level below 60 % of the strongest (water absorbs red).
CAST_LIMIT = 0.4
# Low contrast: the 1-99 % lightness span covers less than 30 % of the range.
CONTRAST_LIMIT = 0.3
STATS_SIDE = 320  # statistics on a copy this wide (they are percentiles; full size changes nothing)
WB_PERCENTILE = 99.0
CLAHE_CLIP, CLAHE_TILES = 2.0, 8


@dataclass
class EnhancePlan:
    """What happens to each image, and the statistics behind the choice."""

    method: str
    per_image: dict[str, list[str]]  # name -> steps applied, in order ("wb", "clahe", "dehaze"); [] = none
    stats: dict[str, dict[str, float]] = field(default_factory=dict)  # name -> {"cast", "contrast"}
    wb_gains: list[float] | None = None  # RGB multipliers of the set (wb only)
    low_contrast: bool = False

    def record(self) -> dict:
        steps = {"+".join(s) or "none" for s in self.per_image.values()}
        return {
            "method": self.method,
            "applied": sorted(steps),
            "low_contrast": self.low_contrast,
            "limits": {"cast": CAST_LIMIT, "contrast": CONTRAST_LIMIT},
            "wb_gains": self.wb_gains,
            "per_image": {n: {"steps": s, **self.stats.get(n, {})} for n, s in self.per_image.items()},
        }

    @property
    def changes_pixels(self) -> bool:
        return any(self.per_image.values())


def _small(image: np.ndarray) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if w <= STATS_SIDE:
        return image
    return cv2.resize(image, (STATS_SIDE, max(1, round(h * STATS_SIDE / w))), interpolation=cv2.INTER_AREA)


def image_statistics(rgb: np.ndarray) -> dict[str, float]:
    """``cast`` and ``contrast`` of a uint8 RGB image (see the module docstring)."""
    import cv2

    small = _small(rgb)
    bright = np.percentile(small.reshape(-1, 3).astype(np.float32), WB_PERCENTILE, axis=0)
    cast = 1.0 - float(bright.min()) / max(float(bright.max()), 1.0)
    lightness = cv2.cvtColor(small, cv2.COLOR_RGB2LAB)[..., 0].astype(np.float32) / 255.0
    lo, hi = np.percentile(lightness, [1.0, 99.0])
    return {"cast": round(cast, 4), "contrast": round(float(hi - lo), 4)}


def white_balance_gains(images: list[np.ndarray]) -> np.ndarray:
    """Per-channel gains that map the set's 99th percentile of each channel to 255."""
    pixels = np.concatenate([_small(im).reshape(-1, 3) for im in images]).astype(np.float32)
    bright = np.percentile(pixels, WB_PERCENTILE, axis=0)
    return 255.0 / np.maximum(bright, 1.0)


def plan(method: str, names: list[str], read) -> EnhancePlan:
    """Decide the steps for every image; ``read(name)`` returns its uint8 RGB pixels."""
    if method not in METHODS:
        raise ValueError(f"unknown enhancement {method!r}; choose one of {', '.join(METHODS)}")
    stats = {}
    for name in names:
        stats[name] = image_statistics(read(name))
    median_contrast = float(np.median([s["contrast"] for s in stats.values()]))
    low = median_contrast < CONTRAST_LIMIT
    if method == "none":
        return EnhancePlan(method, {n: [] for n in names}, stats, None, low)
    if method in ("wb", "clahe", "dehaze"):
        per_image = {n: [method] for n in names}
    else:
        per_image = {}
        for name, s in stats.items():
            steps = []
            if s["cast"] > CAST_LIMIT:
                steps.append("wb")
            if s["contrast"] < CONTRAST_LIMIT:
                steps.append("clahe")
            per_image[name] = steps
    gains = None
    if any("wb" in s for s in per_image.values()):
        gains = white_balance_gains([read(n) for n in names if "wb" in per_image[n]])
        gains = [round(float(g), 6) for g in gains]
    return EnhancePlan(method, per_image, stats, gains, low)


def apply(rgb: np.ndarray, steps: list[str], gains: list[float] | None = None) -> np.ndarray:
    """The enhanced uint8 RGB image (steps in order)."""
    import cv2

    out = rgb
    for step in steps:
        if step == "wb":
            out = np.clip(out.astype(np.float32) * np.asarray(gains, np.float32), 0, 255).round().astype(np.uint8)
        elif step == "clahe":
            lab = cv2.cvtColor(out, cv2.COLOR_RGB2LAB)
            clahe = cv2.createCLAHE(clipLimit=CLAHE_CLIP, tileGridSize=(CLAHE_TILES, CLAHE_TILES))
            lab[..., 0] = clahe.apply(np.ascontiguousarray(lab[..., 0]))
            out = cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)
        elif step == "dehaze":
            from pipelines.hazelines import dehaze_image

            medium = "water" if image_statistics(out)["cast"] > CAST_LIMIT else "fog"
            restored = dehaze_image(out.astype(np.float32) / 255.0, medium=medium).restored
            out = np.clip(np.asarray(restored) * 255.0, 0, 255).round().astype(np.uint8)
        else:
            raise ValueError(f"unknown enhancement step {step!r}")
    return out


def write_enhanced(plan_: EnhancePlan, source: Path, names: list[str], out: Path, read, progress_step=None) -> None:
    """Enhanced copies of ``names`` under ``out`` with the same file names (JPEG at quality 98, else lossless).

    PNGs are written at zlib level 1: they are read once by SIFT and deleted, so speed beats size.
    """
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        image = apply(read(name), plan_.per_image[name], plan_.wb_gains)
        target = out / name
        target.parent.mkdir(parents=True, exist_ok=True)
        suffix = target.suffix.lower()
        params = ([cv2.IMWRITE_JPEG_QUALITY, 98] if suffix in (".jpg", ".jpeg")
                  else [cv2.IMWRITE_PNG_COMPRESSION, 1] if suffix == ".png" else [])
        if not cv2.imwrite(str(target), np.ascontiguousarray(image[:, :, ::-1]), params):
            raise OSError(f"could not write the enhanced copy of {Path(source) / name}")
        if progress_step is not None:
            progress_step()
