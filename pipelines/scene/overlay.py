"""Burnt-in overlays (a timestamp, a logo) found in an image sequence, and the SIFT mask that hides them.

Dive cameras, dashcams and drones stamp text into every frame at the same pixels. SIFT finds strong
corners there, and they match every frame to every other at zero motion: wrong loop closures, pairs that
verify as a pure rotation, and features spent on the text that the scene needed (the feature cap keeps
the strongest). An overlay is what stays put while the scene moves:

1. a sample of up to SAMPLE_FRAMES frames, evenly spaced, decoded in grey at half size;
2. a pixel is *still* when its temporal standard deviation is below STILL_STD (JPEG noise on text edges
   stays below it) and *textured* when the median frame has an edge there (gradient above EDGE_LEVEL):
   text and logos are both, a moving scene averages to a blur (no edges) and flat water or sky (no
   edges) is ignored whether it moves or not;
3. still, textured pixels are joined into blobs (a closing wider than a space between words), and each blob's
   bounding box, widened by three line heights left and right so that the digits that change (the
   seconds) are covered too, and by half a line height above and below, is masked;
4. the mask is dropped when it would cover more than MAX_FRACTION of the frame: then the scene itself
   stands still (a tripod shot), and masking it would leave nothing to match.

The result is a mask image for COLMAP (0 = no features, 255 = features), the same for every frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

SAMPLE_FRAMES = 40
MIN_FRAMES = 5
STILL_STD = 6.0 / 255      # temporal std of a still pixel (8-bit JPEG noise on text edges is below it)
EDGE_LEVEL = 40.0 / 255    # gradient (Sobel magnitude / 4, per pixel at half size) of an overlay edge
MIN_PIXELS = 12            # a blob of fewer still edge pixels (at half size) is noise
MAX_FRACTION = 0.2         # a mask larger than this is not an overlay


@dataclass
class Overlay:
    """The regions found, the mask (None when nothing is masked) and what the report says."""

    regions: list[tuple[int, int, int, int]]  # x0, y0, x1, y1 in full-size pixels, x1/y1 exclusive
    size: tuple[int, int]                      # width, height of the frames
    reason: str
    frames_used: int = 0
    still_fraction: float = 0.0
    mask: np.ndarray | None = field(default=None, repr=False)  # uint8 [h, w], 0 where masked

    @property
    def fraction(self) -> float:
        return 0.0 if self.mask is None else float((self.mask == 0).mean())

    def record(self) -> dict:
        return {"masked": self.mask is not None, "regions": [list(r) for r in self.regions],
                "fraction": round(self.fraction, 5), "frames_used": self.frames_used,
                "still_fraction": round(self.still_fraction, 5), "reason": self.reason}


def sample(names: list[str], count: int = SAMPLE_FRAMES) -> list[str]:
    if len(names) <= count:
        return list(names)
    picks = np.linspace(0, len(names) - 1, count).round().astype(int)
    return [names[i] for i in sorted(set(picks.tolist()))]


def _gradient(image: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude / 4: about the intensity step per pixel."""
    import cv2

    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
    return np.hypot(gx, gy) / 4.0


def detect(names: list[str], read_grey: Callable[[str], np.ndarray], size: tuple[int, int]) -> Overlay:
    """Find burnt-in overlays in ``names`` (in sequence order).

    ``read_grey(name)``: a grey uint8 image at half size; ``size``: (width, height) of the photos, to
    scale the regions back (photos of another size than the first are not checked).
    """
    import cv2

    chosen = sample(names)
    width, height = size
    if len(chosen) < MIN_FRAMES:
        return Overlay([], (width, height), f"not checked: {len(chosen)} images (at least {MIN_FRAMES} needed)")
    frames = [read_grey(n) for n in chosen]
    if len({f.shape for f in frames}) != 1:
        return Overlay([], (width, height), "not checked: the images differ in size")
    stack = np.stack(frames).astype(np.float32) / 255.0
    n = len(frames)
    deviation = stack.std(axis=0)
    edges = _gradient(np.median(stack, axis=0))
    still = (deviation < STILL_STD) & (edges > EDGE_LEVEL)
    h, w = still.shape
    # Join the characters of a line: a closing wider than the gap between two words (a double space).
    joint_h = max(3, round(h / 60)) | 1
    joint_w = max(9, round(w / 30)) | 1
    closed = cv2.morphologyEx(still.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((joint_h, joint_w), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    scale_x, scale_y = width / w, height / h
    regions = []
    for k in range(1, count):
        x, y, bw, bh, _ = stats[k]
        if int(still[labels == k].sum()) < MIN_PIXELS:
            continue
        # The digits that change (seconds) sit beside the still ones along the line: two characters'
        # width each way (three line heights) covers them; half a line height above and below covers
        # the outline.
        pad_x, pad_y = 3 * bh, max(1, bh // 2)
        x0, y0 = max(0, x - pad_x), max(0, y - pad_y)
        x1, y1 = min(w, x + bw + pad_x), min(h, y + bh + pad_y)
        regions.append((int(np.floor(x0 * scale_x)), int(np.floor(y0 * scale_y)),
                        int(np.ceil(x1 * scale_x)), int(np.ceil(y1 * scale_y))))
    still_fraction = float(still.mean())
    if not regions:
        return Overlay([], (width, height), "none found", n, still_fraction)
    mask = np.full((height, width), 255, np.uint8)
    for x0, y0, x1, y1 in regions:
        mask[y0:y1, x0:x1] = 0
    masked = float((mask == 0).mean())
    if masked > MAX_FRACTION:
        return Overlay(regions, (width, height), f"not masked: {masked:.0%} of the frame stays still "
                       f"(> {MAX_FRACTION:.0%}; not an overlay)", n, still_fraction)
    where = ", ".join(f"{x1 - x0}x{y1 - y0} px at ({x0}, {y0})" for x0, y0, x1, y1 in regions[:4])
    more = f" and {len(regions) - 4} more" if len(regions) > 4 else ""
    return Overlay(regions, (width, height), f"masked {len(regions)} region(s) that stay still while the scene "
                   f"moves: {where}{more}", n, still_fraction, mask)
