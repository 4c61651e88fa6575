"""Image and depth-map files: PNG (8- and 16-bit), .npy, 16-bit depth PNGs and colour-mapped depth.

Every writer goes through ``common.atomic`` (temporary name beside the target, then rename), so a reader
never sees a half-written file. Depth ≤ 0 or non-finite means "no depth" throughout.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from ..common.atomic import atomic_path, write_bytes
from ..common.errors import UserError

DEPTH_PNG_SCALE = 1000.0
DEPTH_PNG_UNIT = "1/scale of a scene unit (millimetres when the scene is in metres)"
_UINT16_MAX = 65535


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float in [0, 1] → uint8 (×255, rounded, clipped; NaN → 0). uint8 passes through, bool → 0/255,
    uint16 → rounded /257."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.bool_:
        return image.astype(np.uint8) * 255
    if image.dtype == np.uint16:
        return np.round(image.astype(np.float64) / 257.0).astype(np.uint8)
    if not np.issubdtype(image.dtype, np.floating):
        raise TypeError(f"to_uint8 takes float, uint8, uint16 or bool images, got {image.dtype}")
    scaled = np.nan_to_num(image.astype(np.float64) * 255.0, nan=0.0, posinf=255.0, neginf=0.0)
    return np.clip(np.rint(scaled), 0, 255).astype(np.uint8)


def _png_pixels(image: np.ndarray) -> np.ndarray:
    """The array cv2 should encode: BGR for colour, uint8 or uint16."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        if image.dtype in (np.uint8, np.uint16):
            return np.ascontiguousarray(image)
        return to_uint8(image)
    if image.ndim == 3 and image.shape[2] == 3:
        pixels = image if image.dtype in (np.uint8, np.uint16) else to_uint8(image)
        return np.ascontiguousarray(pixels[:, :, ::-1])
    raise ValueError(f"write_png takes RGB [H, W, 3] or gray [H, W] / [H, W, 1] images, got shape {list(image.shape)}")


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write an RGB [H, W, 3] or gray [H, W] / [H, W, 1] image as PNG, atomically.

    Floats are taken as [0, 1] and stored as 8-bit (:func:`to_uint8`); uint8 and uint16 are stored as they
    are (8- or 16-bit PNG). Raises on an unsupported array or a failed encode / write.
    """
    import cv2

    pixels = _png_pixels(image)
    if pixels.size == 0:
        raise ValueError(f"{path}: empty image")
    ok, buf = cv2.imencode(".png", pixels)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return write_bytes(Path(path), buf.tobytes())


def write_npy(path: Path, array: np.ndarray) -> Path:
    """``np.save`` to ``path`` (no pickles), atomically."""
    path = Path(path)
    array = np.asarray(array)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, array, allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def _depth_2d(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W] or [H, W, 1], got shape {list(depth.shape)}")
    return depth.astype(np.float64)


def _valid(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


def write_depth_png16(path: Path, depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> dict:
    """Depth [H, W] as a 16-bit PNG of round(depth × scale), atomically.

    Pixels with depth ≤ 0 or non-finite are 0. Valid depths that would round to 0 are stored as 1 so they
    stay valid; depths above 65535 / scale are clipped to 65535. Returns {"scale", "clipped_fraction" (of the
    valid pixels), "valid_fraction" (of all pixels), "unit"}.
    """
    scale = float(scale)
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"depth PNG scale must be a positive number, got {scale!r}")
    d = _depth_2d(depth)
    valid = _valid(d)
    q = np.zeros(d.shape, dtype=np.float64)
    q[valid] = np.rint(d[valid] * scale)
    clipped = valid & (q > _UINT16_MAX)
    q[valid] = np.clip(q[valid], 1, _UINT16_MAX)
    n_valid = int(valid.sum())
    write_png(Path(path), q.astype(np.uint16))
    return {
        "scale": scale,
        "clipped_fraction": float(clipped.sum()) / n_valid if n_valid else 0.0,
        "valid_fraction": n_valid / d.size if d.size else 0.0,
        "unit": DEPTH_PNG_UNIT,
    }


def read_depth_png16(path: Path, scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """float32 depth [H, W] from a 16-bit depth PNG (stored value / scale; 0 stays 0 = no depth)."""
    import cv2

    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data is not None and data.size else None
    if img is None:
        raise UserError("cannot be read as a PNG", path)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise UserError(f"not a 16-bit single-channel depth PNG ({img.dtype}, shape {list(img.shape)})", path)
    return (img.astype(np.float64) / float(scale)).astype(np.float32)


def _colormap_lut(cmap: str) -> np.ndarray:
    """[256, 3] uint8 table of a matplotlib colormap (matplotlib imported here, headless)."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    try:
        colormap = matplotlib.colormaps[cmap]
    except KeyError:
        raise ValueError(f"unknown matplotlib colormap {cmap!r}") from None
    rgba = colormap(np.linspace(0.0, 1.0, 256))
    return np.clip(np.rint(rgba[:, :3] * 255.0), 0, 255).astype(np.uint8)


def colorize_depth(
    depth: np.ndarray, lo: float | None = None, hi: float | None = None, cmap: str = "turbo"
) -> tuple[np.ndarray, tuple[float, float]]:
    """(RGB uint8 [H, W, 3], (lo, hi)): depth mapped linearly onto a matplotlib colormap.

    Near (``lo``) is the high end of the map (red in turbo), far (``hi``) the low end; depths outside
    [lo, hi] are clamped. Without ``lo`` / ``hi`` they are the 2nd / 98th percentile of the valid depths.
    Invalid pixels (≤ 0 or non-finite) are black. With no valid pixel and no range given, (0, 1) is used.
    """
    d = _depth_2d(depth)
    valid = _valid(d)
    if valid.any() and (lo is None or hi is None):
        p_lo, p_hi = np.percentile(d[valid], [2.0, 98.0])
        lo = float(p_lo) if lo is None else float(lo)
        hi = float(p_hi) if hi is None else float(hi)
    lo = 0.0 if lo is None else float(lo)
    hi = 1.0 if hi is None else float(hi)
    if hi < lo:
        raise ValueError(f"colorize_depth range has hi < lo ({hi} < {lo})")
    span = hi - lo
    if not span > 0:
        span = max(abs(lo) * 1e-6, 1e-12)
    lut = _colormap_lut(cmap)
    t = np.zeros(d.shape, dtype=np.float64)
    t[valid] = np.clip((hi - d[valid]) / span, 0.0, 1.0)
    out = lut[np.rint(t * 255.0).astype(np.intp)]
    out[~valid] = 0
    return out, (lo, hi)
