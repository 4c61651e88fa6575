"""Finding and checking input photos."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..common.errors import UserError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


def list_images(folder: Path) -> list[str]:
    """Image file names directly in ``folder``, sorted; a UserError if the folder is missing or has none."""
    folder = Path(folder)
    if not folder.exists():
        raise UserError("image folder not found", folder)
    if not folder.is_dir():
        raise UserError("not a folder", folder)
    names = sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise UserError(f"no images found (looked for {', '.join(IMAGE_SUFFIXES)})", folder)
    return names


def read_image(path: Path) -> np.ndarray:
    """uint8 RGB image [H, W, 3]; a UserError naming the file if it cannot be decoded."""
    import cv2

    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    # IGNORE_ORIENTATION: the pixels COLMAP sees (it ignores EXIF rotation), so they match the model
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    image = cv2.imdecode(data, flags) if data is not None and data.size else None
    if image is None:
        raise UserError("cannot be read as an image (corrupt, truncated or unsupported format)", path)
    return np.ascontiguousarray(image[:, :, ::-1])


def check_images(folder: Path, names: list[str], skip_bad: bool) -> tuple[list[str], list[str]]:
    """(readable names, bad names). Without ``skip_bad`` the first bad image is a UserError."""
    import cv2

    good, bad = [], []
    for name in names:
        path = Path(folder) / name
        data = np.fromfile(str(path), dtype=np.uint8)
        ok = data.size > 0 and cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None
        # A truncated JPEG still decodes partially; cv2 warns but returns an image, so also check the end marker.
        if ok and path.suffix.lower() in (".jpg", ".jpeg") and not _jpeg_complete(data):
            ok = False
        if ok:
            good.append(name)
        elif skip_bad:
            bad.append(name)
        else:
            raise UserError("cannot be read as an image (corrupt or truncated); --skip-bad skips such images", path)
    return good, bad


def _jpeg_complete(data: np.ndarray) -> bool:
    tail = data[-64:].tobytes().rstrip(b"\0\r\n ")
    return tail.endswith(b"\xff\xd9")
