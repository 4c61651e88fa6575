"""Albedo textures from scikit-image's bundled images (no download), tiled and mip-mapped.

Minified textures alias into view-dependent noise that SIFT cannot match across views, so every
texture is sampled trilinearly from a mip pyramid at the level that matches the pixel footprint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Images bundled with scikit-image itself (skimage.data functions that load offline).
BUNDLED = (
    "astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field",
    "brick", "grass", "gravel", "camera", "coins", "moon", "clock", "text", "page",
)


@dataclass(frozen=True)
class MipTexture:
    """An RGB albedo texture in [0, 1] with its mip pyramid; one tile spans uv ∈ [0, 1)²."""

    name: str
    levels: tuple[np.ndarray, ...]  # each [h_l, w_l, 3] float32, level 0 full resolution

    @property
    def width(self) -> int:
        return self.levels[0].shape[1]


def _load_rgb(name: str) -> np.ndarray:
    from skimage import data

    image = np.asarray(getattr(data, name)())
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = image[..., :3].astype(np.float32) / 255.0
    return image


def _halve(image: np.ndarray) -> np.ndarray:
    h, w = (image.shape[0] // 2) * 2, (image.shape[1] // 2) * 2
    image = image[:h, :w]
    return 0.25 * (image[0::2, 0::2] + image[1::2, 0::2] + image[0::2, 1::2] + image[1::2, 1::2])


def make_texture(name: str, tint: tuple[float, float, float] = (1.0, 1.0, 1.0),
                 contrast: float = 1.0, max_size: int = 512) -> MipTexture:
    """Load a bundled image, crop it square-ish to at most ``max_size``, tint it and build its pyramid.

    ``contrast`` stretches the albedo around its mean (grey images such as gravel are flat otherwise);
    the result is clipped to [0.02, 0.98] so that no surface is perfectly black or white.
    """
    image = _load_rgb(name)
    image = image[: max_size, : max_size]
    mean = image.mean(axis=(0, 1), keepdims=True)
    image = mean + contrast * (image - mean)
    image = np.clip(image * np.asarray(tint, np.float32), 0.02, 0.98).astype(np.float32)
    levels = [image]
    while min(levels[-1].shape[:2]) >= 4:
        levels.append(_halve(levels[-1]).astype(np.float32))
    return MipTexture(name=name, levels=tuple(levels))


def mosaic(tiles: list[MipTexture], columns: int, name: str) -> MipTexture:
    """Several textures side by side in one tile (for the large ground plane: no visible repeats)."""
    size = min(min(t.levels[0].shape[:2]) for t in tiles)
    rows = [np.concatenate([t.levels[0][:size, :size] for t in tiles[r * columns:(r + 1) * columns]], axis=1)
            for r in range(len(tiles) // columns)]
    image = np.concatenate(rows, axis=0).astype(np.float32)
    levels = [image]
    while min(levels[-1].shape[:2]) >= 4:
        levels.append(_halve(levels[-1]).astype(np.float32))
    return MipTexture(name=name, levels=tuple(levels))


def _bilinear_wrap(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around; (u, v) in tile units, texel centres at (i + 0.5) / size."""
    h, w = image.shape[:2]
    x = np.mod(u, 1.0) * w - 0.5
    y = np.mod(v, 1.0) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    x0 = x0.astype(np.int64) % w
    y0 = y0.astype(np.int64) % h
    x1 = (x0 + 1) % w
    y1 = (y0 + 1) % h
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def sample(texture: MipTexture, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Trilinear lookup: ``footprint`` is the pixel's size in level-0 texels (≤ 1 → level 0).

    u, v, footprint: [N]; returns [N, 3] float32.
    """
    n_levels = len(texture.levels)
    level = np.clip(np.log2(np.maximum(footprint, 1.0)), 0.0, n_levels - 1.0)
    lower = np.floor(level).astype(np.int64)
    blend = (level - lower).astype(np.float32)[:, None]
    out = np.empty((u.shape[0], 3), np.float32)
    for l in np.unique(lower):
        idx = np.nonzero(lower == l)[0]
        a = _bilinear_wrap(texture.levels[l], u[idx], v[idx])
        if l + 1 < n_levels:
            b = _bilinear_wrap(texture.levels[l + 1], u[idx], v[idx])
            out[idx] = a + (b - a) * blend[idx]
        else:
            out[idx] = a
    return out
