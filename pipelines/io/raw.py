"""Camera RAW photos (rawpy, i.e. LibRaw) decoded to linear light, and their 8-bit sRGB copies.

A RAW file holds the sensor's counts, which are linear in light; the medium's law wants linear light
(SPEC §1a). LibRaw demosaics with the camera's own white balance and no tone curve:

    postprocess(gamma=(1, 1), no_auto_bright=True, use_camera_wb=True, output_bps=16) / 65535

gives linear camera-white-balanced RGB in [0, 1] (LibRaw's output colour space, sRGB primaries by
default). The workspace keeps photos as 8-bit PNGs encoded with the sRGB curve
(pipelines.io.encoding.to_uint8(linear, "srgb")), which SIFT reads as it reads any photo and training
decodes back to linear light.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..common.errors import UserError

RAW_SUFFIXES = (".dng", ".cr2", ".nef", ".arw", ".raf", ".rw2", ".orf")
ENCODING = "srgb"  # the curve the developed copies are written with


def list_raw(folder: Path) -> list[str]:
    """RAW file names directly in ``folder``, sorted (empty when there are none)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in RAW_SUFFIXES)


def read_linear(path: Path) -> np.ndarray:
    """float32 [H, W, 3] linear camera-white-balanced RGB in [0, 1]; a UserError naming the file when LibRaw
    cannot read it."""
    import rawpy

    path = Path(path)
    try:
        with rawpy.imread(str(path)) as raw:
            counts = raw.postprocess(gamma=(1, 1), no_auto_bright=True, use_camera_wb=True, output_bps=16)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"cannot be decoded as a camera RAW file ({reason})", path) from None
    return counts.astype(np.float32) / np.float32(65535.0)


def developed_name(raw_name: str) -> str:
    return f"{Path(raw_name).stem}.png"


def develop(folder: Path, names: list[str], out: Path, progress=None) -> list[str]:
    """Write each RAW photo of ``folder`` as ``out/<stem>.png``: 8-bit, sRGB-encoded linear light. Returns the
    PNG names; two RAW files with one stem are a UserError."""
    from .encoding import to_uint8
    from .maps import write_png

    stems: dict[str, str] = {}
    for name in names:
        png = developed_name(name)
        if png in stems:
            raise UserError(f"{stems[png]} and {name} would both become {png}; rename one", folder)
        stems[png] = name
    written = []
    for name in names:
        write_png(Path(out) / developed_name(name), to_uint8(read_linear(Path(folder) / name), ENCODING))
        written.append(developed_name(name))
        if progress is not None:
            progress()
    return written
