"""MP4 video through OpenCV: writing frame by frame (atomically), side-by-side panels, reading back its size.

The pip builds of OpenCV ship FFmpeg without an H.264 encoder, so ``avc1`` fails to open there; the
MPEG-4 Part 2 codec (``mp4v``) is always present and is what :func:`write_video` uses by default.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Iterable

import numpy as np

DEFAULT_FOURCC = "mp4v"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pad_even(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    ph, pw = h % 2, w % 2
    if ph or pw:
        frame = np.pad(frame, ((0, ph), (0, pw), (0, 0)), mode="edge")
    return frame


def _check_frame(frame: np.ndarray, index: int, size: tuple[int, int] | None) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(
            f"video frame {index} must be an RGB uint8 array [H, W, 3], got {frame.dtype} {list(frame.shape)}"
        )
    if size is not None and frame.shape[:2] != size:
        raise ValueError(f"video frame {index} is {frame.shape[1]}x{frame.shape[0]}, the first was {size[1]}x{size[0]}")
    return frame


def write_video(path: Path, frames: Iterable[np.ndarray], fps: float, fourcc: str = DEFAULT_FOURCC) -> int:
    """Write RGB uint8 frames [H, W, 3] (all one size) to an MP4 at ``path``; returns the number of frames.

    Frames are consumed one at a time, so a generator keeps memory bounded. Odd widths or heights are padded
    to even by repeating the last column / row. The video is written to a hidden temporary ``.mp4`` beside
    ``path`` and renamed over it only once complete; on any error the temporary file is removed and ``path``
    is left as it was. The folder must exist. A writer that cannot open is a RuntimeError.
    """
    import cv2

    path = Path(path)
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if len(fourcc) != 4:
        raise ValueError(f"fourcc must be four characters, got {fourcc!r}")
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp.mp4")
    writer = None
    count = 0
    size = None
    try:
        for frame in frames:
            frame = _check_frame(frame, count, size)
            if writer is None:
                size = frame.shape[:2]
                h, w = size[0] + size[0] % 2, size[1] + size[1] % 2
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
                if not writer.isOpened():
                    writer.release()
                    writer = None
                    raise RuntimeError(
                        f"{path}: cannot open a video writer (fourcc {fourcc!r}, {w}x{h} at {fps:g} fps); "
                        f"does the folder {path.parent} exist and is it writable?"
                    )
            writer.write(np.ascontiguousarray(_pad_even(frame)[:, :, ::-1]))
            count += 1
        if writer is None:
            raise ValueError(f"{path}: no frames to write")
        writer.release()
        writer = None
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise RuntimeError(f"{path}: the video writer produced no file")
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if writer is not None:
            writer.release()
        tmp.unlink(missing_ok=True)
        raise
    return count


def read_video_info(path: Path) -> tuple[int, int, int, float]:
    """(frame_count, width, height, fps) of a video; frames are counted by decoding them all."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise RuntimeError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise RuntimeError(f"{path}: cannot be opened as a video")
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        ok, first = cap.read()
        if not ok or first is None:
            return 0, int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), fps
        height, width = first.shape[:2]
        count = 1
        while cap.grab():
            count += 1
        return count, int(width), int(height), fps
    finally:
        cap.release()


def _draw_label(image: np.ndarray, text: str) -> None:
    """Light text on a dark box in the top-left corner, sized to the image height (in place)."""
    import cv2

    h, w = image.shape[:2]
    font = cv2.FONT_HERSHEY_SIMPLEX
    (_, ref_h), _ = cv2.getTextSize("Hg", font, 1.0, 1)
    text_px = max(9.0, 0.04 * h)  # cap height in pixels: 9 px at 100 px tall, ~29 px at 720 px
    scale = text_px / ref_h
    thickness = max(1, int(round(scale * 1.6)))

    def measure(scale: float, thickness: int) -> tuple[int, int, int]:
        (tw, _), _ = cv2.getTextSize(text, font, scale, thickness)
        (_, th), base = cv2.getTextSize("Hg", font, scale, thickness)  # one box height whatever the letters
        return tw, th, base

    tw, th, base = measure(scale, thickness)
    margin = max(2, int(round(0.3 * th)))
    if tw + 3 * margin > w:  # a narrow panel: shrink to fit
        scale *= max(0.1, (w - 3 * margin) / max(tw, 1))
        thickness = max(1, int(round(scale * 1.6)))
        tw, th, base = measure(scale, thickness)
    x0, y0 = margin, margin
    x1, y1 = min(w - 1, x0 + tw + 2 * margin), min(h - 1, y0 + th + base + 2 * margin)
    cv2.rectangle(image, (x0, y0), (x1, y1), (0, 0, 0), thickness=-1)
    cv2.putText(image, text, (x0 + margin, y0 + margin + th), font, scale, (255, 255, 255), thickness, cv2.LINE_AA)


def side_by_side(left: np.ndarray, right: np.ndarray, labels: tuple[str, str] | None = ("rgb", "clean")) -> np.ndarray:
    """Two equal-size RGB uint8 images side by side [H, 2W, 3], each labelled in its top-left corner.

    ``labels=None`` (or an empty string for one side) draws no label there.
    """
    left, right = np.asarray(left), np.asarray(right)
    for name, img in (("left", left), ("right", right)):
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"{name} image must be RGB uint8 [H, W, 3], got {img.dtype} {list(img.shape)}")
    if left.shape != right.shape:
        raise ValueError(f"side_by_side needs equal sizes, got {list(left.shape)} and {list(right.shape)}")
    labels = ("", "") if labels is None else tuple(labels)
    if len(labels) != 2:
        raise ValueError(f"side_by_side takes two labels, got {len(labels)}")
    panels = []
    for img, text in zip((left, right), labels):
        panel = np.ascontiguousarray(img).copy()
        if text:
            _draw_label(panel, str(text))
        panels.append(panel)
    return np.concatenate(panels, axis=1)
