"""How the values in an image file relate to light (SPEC §1a).

The medium's law, I = J t + A (1 − t), holds for radiance, which is linear in light; a photo's file holds
values encoded by a transfer curve. ``srgb`` is IEC 61966-2-1's curve (nearly every JPEG and PNG), ``linear``
the identity (scenes rendered in linear light and written as is, as `synth` writes by default). Training
decodes a photo to linear light once, when it is read, and every image written is encoded back.

    decode (file value V -> linear L):  L = V / 12.92                  for V ≤ 0.04045
                                        L = ((V + 0.055) / 1.055)^2.4   otherwise
    encode (linear L -> file value V):  V = 12.92 L                    for L ≤ 0.0031308
                                        V = 1.055 L^(1/2.4) − 0.055     otherwise

Both functions take numpy arrays or torch tensors, keep their dtype and device, and are differentiable in
torch (the photometric loss may compare encoded values). Values below 0 are clamped to 0 before the power;
values above 1 follow the curve (a render may overshoot).
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

ENCODINGS = ("srgb", "linear")
Array = TypeVar("Array")

_V_KNEE, _L_KNEE, _SLOPE, _A, _GAMMA = 0.04045, 0.0031308, 12.92, 0.055, 2.4


def check(encoding: str) -> str:
    """``encoding`` if it is one of ENCODINGS, else a ValueError naming the choices."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; choose one of {', '.join(ENCODINGS)}")
    return encoding


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def srgb_decode(x: Array) -> Array:
    """sRGB file values in [0, 1] -> linear light (see the module docstring)."""
    if _is_torch(x):
        import torch

        low = x / _SLOPE
        high = ((x.clamp_min(_V_KNEE) + _A) / (1 + _A)) ** _GAMMA
        return torch.where(x <= _V_KNEE, low, high)
    x = np.asarray(x)
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64
    xf = x.astype(np.float64)
    out = np.where(xf <= _V_KNEE, xf / _SLOPE, ((np.maximum(xf, _V_KNEE) + _A) / (1 + _A)) ** _GAMMA)
    return out.astype(dtype)


def srgb_encode(x: Array) -> Array:
    """Linear light -> sRGB file values (see the module docstring)."""
    if _is_torch(x):
        import torch

        low = x.clamp_min(0.0) * _SLOPE
        # the power's gradient is finite where it is taken (above the knee), and 0 in the other branch
        high = (1 + _A) * x.clamp_min(_L_KNEE) ** (1 / _GAMMA) - _A
        return torch.where(x <= _L_KNEE, low, high)
    x = np.asarray(x)
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64
    xf = x.astype(np.float64)
    out = np.where(xf <= _L_KNEE, np.maximum(xf, 0.0) * _SLOPE,
                   (1 + _A) * np.maximum(xf, _L_KNEE) ** (1 / _GAMMA) - _A)
    return out.astype(dtype)


def decode(x: Array, encoding: str) -> Array:
    """File values -> linear light under ``encoding`` (the identity for ``linear``)."""
    return srgb_decode(x) if check(encoding) == "srgb" else x


def encode(x: Array, encoding: str) -> Array:
    """Linear light -> file values under ``encoding`` (the identity for ``linear``)."""
    return srgb_encode(x) if check(encoding) == "srgb" else x


def decode_table(encoding: str) -> np.ndarray:
    """float32 [256]: the linear value of each 8-bit file value (``table[pixels]`` decodes a photo exactly as
    ``decode(pixels / 255)``; for ``linear`` it is ``pixels / 255`` in float32, bit for bit)."""
    codes = np.arange(256, dtype=np.float32) / np.float32(255.0)
    return codes if check(encoding) == "linear" else srgb_decode(codes.astype(np.float64)).astype(np.float32)


def decode_8bit(values, encoding: str) -> np.ndarray:
    """8-bit file values (any shape) -> float64 linear light under ``encoding``: ``values / 255`` for
    ``linear``, the decode table's entries for ``srgb`` (the colours of SfM points, as the photos decode)."""
    values = np.asarray(values)
    if check(encoding) == "linear":
        return values.astype(np.float64) / 255.0
    return decode_table(encoding).astype(np.float64)[values.astype(np.uint8)]


def to_uint8(linear: np.ndarray, encoding: str) -> np.ndarray:
    """Linear light [.., 3] -> the 8-bit file values under ``encoding`` (rounded, clipped to [0, 255], NaN 0)."""
    from .maps import to_uint8 as quantize

    return quantize(encode(np.asarray(linear, np.float64), encoding))
