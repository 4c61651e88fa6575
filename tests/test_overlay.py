"""Burnt-in overlays: found where pixels stay still while the scene moves, and nowhere else."""

from __future__ import annotations

import cv2
import numpy as np

from pipelines.scene import overlay

W, H = 640, 360


def _scene(seed: int = 0) -> np.ndarray:
    """A wide textured panorama (blurred noise with some larger blobs) that the frames pan across."""
    rng = np.random.default_rng(seed)
    fine = cv2.GaussianBlur(rng.uniform(0, 255, (H, 4 * W)).astype(np.float32), (0, 0), 1.5)
    coarse = cv2.GaussianBlur(rng.uniform(0, 255, (H, 4 * W)).astype(np.float32), (0, 0), 12)
    return np.clip(0.5 * (fine - fine.mean()) * 3 + 1.5 * (coarse - coarse.mean()) * 3 + 128, 0, 255)


def _stamp(image: np.ndarray, i: int) -> np.ndarray:
    text = f"2026-08-14  10:21:{(37 + 3 * i) % 60:02d}"
    out = image.copy()
    for colour, thickness in ((0, 3), (255, 1)):
        cv2.putText(out, text, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, thickness, cv2.LINE_AA)
    return out


def _text_pixels(count: int) -> np.ndarray:
    union = np.zeros((H, W), bool)
    for i in range(count):
        union |= _stamp(np.full((H, W), 128, np.uint8), i) != 128
    return union


def _detect(frames: list[np.ndarray]) -> overlay.Overlay:
    names = [f"{i:04d}.jpg" for i in range(len(frames))]
    half = {n: cv2.resize(f, (W // 2, H // 2), interpolation=cv2.INTER_AREA) for n, f in zip(names, frames)}
    return overlay.detect(names, half.__getitem__, (W, H))


def _frames(count: int, step: int, stamped: bool) -> list[np.ndarray]:
    scene = _scene()
    frames = []
    for i in range(count):
        frame = scene[:, i * step : i * step + W].astype(np.uint8)
        frames.append(_stamp(frame, i) if stamped else frame)
    # JPEG, as a camera writes them: the still pixels are still only up to compression noise.
    return [cv2.imdecode(cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 90])[1], cv2.IMREAD_GRAYSCALE)
            for f in frames]


def test_timestamp_on_a_moving_scene_is_masked_with_its_changing_digits():
    found = _detect(_frames(20, 37, stamped=True))
    assert found.mask is not None, found.reason
    text = _text_pixels(20)
    masked = found.mask == 0
    # Every pixel the stamp ever touches, the seconds that change included, is inside the mask ...
    assert masked[text].mean() == 1.0
    # ... and the mask is the stamp's corner, not the scene: a few per cent of the frame, top left.
    assert found.fraction < 0.05
    ys, xs = np.nonzero(masked)
    assert ys.max() < 0.2 * H and xs.max() < 0.5 * W
    assert found.record()["masked"] is True and "masked 1 region" in found.reason or "region(s)" in found.reason


def test_no_overlay_no_mask_and_a_still_camera_is_not_masked():
    clean = _detect(_frames(20, 37, stamped=False))
    assert clean.mask is None and clean.reason == "none found"
    # A camera that does not move: the whole textured scene stays still, which is no overlay.
    still = _detect(_frames(20, 0, stamped=True))
    assert still.mask is None and still.reason.startswith("not masked")
    # Too few frames to tell what stays still.
    few = _detect(_frames(4, 37, stamped=True))
    assert few.mask is None and few.reason.startswith("not checked")
