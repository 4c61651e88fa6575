"""Frames of a video chosen for SfM: sharp ones, closer together where the view changes fast.

The video is streamed with OpenCV (cv2.VideoCapture) and never held whole: the first pass decodes each
frame once, measures its sharpness and appends a small grey copy (``ANALYSIS_WIDTH`` wide) to a file on
disk that the selection reads through a memory map; the last pass decodes again and writes only the
chosen frames, full size, as ``frame_<index>.png`` (the index of the frame in the video, from 0).

    sharpness   var(Laplacian) of the small grey copy
    blurred     sharpness < BLUR_RATIO × the median sharpness of the BLUR_WINDOW frames around it, so a
                murky video is judged against itself, not against a fixed number
    overlap     KLT (cv2.goodFeaturesToTrack, then cv2.calcOpticalFlowPyrLK frame to frame) from the last
                kept frame, each track checked forward and backward:
                min(fraction of its corners still tracked inside the frame,
                                1 − median displacement / image width)

A frame is kept when it is the first sharp one, when the overlap with the last kept frame has fallen
below ``threshold`` (at the first sharp frame from there: blurred frames are tracked through, never kept),
and the last sharp frame ends the sequence (unless the view has not moved since the last kept frame). A turn loses the corners quickly and gets more frames than a
slow straight run. ``target`` frames: the threshold is bisected until that many are kept (or as near as
a threshold gets). ``every_s`` seconds: one frame per window of that length instead, the sharpest of
the window's frames that are not blurred.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..common.errors import UserError

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mts", ".m2ts", ".mpg", ".mpeg", ".wmv")
ANALYSIS_WIDTH = 320  # the small grey copy that sharpness and tracking read
BLUR_WINDOW = 15  # frames around a frame whose median sharpness it is judged against
BLUR_RATIO = 0.6  # blurred below this fraction of that median
# Keep a frame when the overlap with the last kept frame falls below this: a fifth of the width gone.
# Underwater video needs close frames (every 2nd pool-turn frame registers 16 of 19, all 38 register).
OVERLAP = 0.8
FB_TOLERANCE_PX = 1.0  # on the small copy
MAX_CORNERS = 300
LAST_OVERLAP = 0.9  # the last sharp frame is kept unless it overlaps the last kept one more than this
MIN_CORNERS = 8  # fewer tracked corners than this: nothing to judge overlap by, the overlap is 0
BISECTION_STEPS = 12


def is_video(path: Path) -> bool:
    return Path(path).is_file() and Path(path).suffix.lower() in VIDEO_SUFFIXES


@dataclass(frozen=True)
class SelectOptions:
    target: int | None = None  # --frames: about this many frames
    every_s: float | None = None  # --every: one frame per this many seconds (overlap not used)
    threshold: float = OVERLAP
    blur_window: int = BLUR_WINDOW
    blur_ratio: float = BLUR_RATIO
    analysis_width: int = ANALYSIS_WIDTH


@dataclass(frozen=True)
class Kept:
    index: int  # frame index in the video, from 0
    time_s: float
    reason: str  # first | overlap | spacing | last
    sharpness: float
    overlap: float | None  # with the previous kept frame when it was kept (overlap reason)


@dataclass
class Selection:
    kept: list[Kept]
    fps: float
    decoded: int  # frames decoded
    blurred: int  # frames judged blurred
    threshold: float | None  # the overlap threshold used (None with every_s)
    size: tuple[int, int]  # (width, height) of the video

    def record(self) -> dict:
        return {"fps": self.fps, "frames_decoded": self.decoded, "size": list(self.size),
                "blurred_frames": self.blurred, "overlap_threshold": self.threshold,
                "kept": [{k: v for k, v in asdict(f).items()} for f in self.kept]}


def frame_name(index: int) -> str:
    return f"frame_{index:06d}.png"


# ------------------------------------------------------------------------------------------ reading


def _open(path: Path):
    import cv2

    path = Path(path)
    if not path.is_file():
        raise UserError("video file not found", path)
    if path.stat().st_size == 0:
        raise UserError("video file is empty", path)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise UserError("cannot be opened as a video (corrupt or unsupported format)", path)
    return cap


def stream(path: Path) -> Iterator[np.ndarray]:
    """Each decoded frame (BGR uint8) in order; the capture is released however the loop ends."""
    cap = _open(path)
    try:
        while True:
            ok, frame = cap.read()
            if not ok or frame is None:
                return
            yield frame
    finally:
        cap.release()


def frame_rate(path: Path) -> float:
    import cv2

    cap = _open(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()
    return fps if math.isfinite(fps) and fps > 0 else 30.0  # a stream without one: 30, recorded as used


def small_grey(frame: np.ndarray, width: int) -> np.ndarray:
    import cv2

    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    h, w = grey.shape
    if w <= width:
        return np.ascontiguousarray(grey)
    height = max(8, int(round(h * width / w)))
    return cv2.resize(grey, (width, height), interpolation=cv2.INTER_AREA)


def sharpness(grey: np.ndarray) -> float:
    import cv2

    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def analyse(path: Path, scratch: Path, width: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """One decoding pass: (sharpness per frame, the small grey copies as a read-only memory map [N, h, w],
    the video's (width, height)). ``scratch`` is a file this writes the copies to."""
    values: list[float] = []
    shape = None
    size = (0, 0)
    with open(scratch, "wb") as fh:
        for frame in stream(path):
            grey = small_grey(frame, width)
            if shape is None:
                shape, size = grey.shape, (int(frame.shape[1]), int(frame.shape[0]))
            elif grey.shape != shape:
                raise UserError(f"frame {len(values)} changes size ({frame.shape[1]}×{frame.shape[0]})", path)
            values.append(sharpness(grey))
            fh.write(grey.tobytes())
    if not values:
        raise UserError("no frame could be decoded (empty, corrupt or unsupported video)", path)
    greys = np.memmap(scratch, dtype=np.uint8, mode="r", shape=(len(values), *shape))
    return np.asarray(values), greys, size


# ------------------------------------------------------------------------------------------ selection


def blurred_frames(values: np.ndarray, window: int, ratio: float) -> np.ndarray:
    """bool [N]: sharpness below ``ratio`` × the median of the ``window`` frames centred on each frame."""
    values = np.asarray(values, np.float64)
    half = max(1, window // 2)
    out = np.zeros(len(values), bool)
    for i in range(len(values)):
        local = values[max(0, i - half): i + half + 1]
        out[i] = values[i] < ratio * float(np.median(local)) or values[i] <= 0.0
    return out


class _Tracker:
    """KLT corners from a reference frame, followed frame to frame."""

    def __init__(self, grey: np.ndarray):
        import cv2

        corners = cv2.goodFeaturesToTrack(grey, maxCorners=MAX_CORNERS, qualityLevel=0.01, minDistance=7,
                                          blockSize=7)
        self.start = np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        self.points = self.start.copy()
        self.alive = np.ones(len(self.start), bool)
        self.previous = grey
        h, w = grey.shape
        self.width, self.height = w, h

    def overlap(self, grey: np.ndarray) -> float:
        import cv2

        if len(self.start) < MIN_CORNERS:
            self.previous = grey
            return 0.0
        idx = np.flatnonzero(self.alive)
        if len(idx):
            lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
            before = self.points[idx].reshape(-1, 1, 2)
            moved, status, _ = cv2.calcOpticalFlowPyrLK(self.previous, grey, before, None, **lk)
            # forward-backward check: a track that does not come back to where it started has drifted
            back, status_back, _ = cv2.calcOpticalFlowPyrLK(grey, self.previous, moved, None, **lk)
            returns = np.linalg.norm((back - before).reshape(-1, 2), axis=1) < FB_TOLERANCE_PX
            moved = moved.reshape(-1, 2)
            inside = (moved[:, 0] >= 0) & (moved[:, 0] < self.width) & (moved[:, 1] >= 0) & (moved[:, 1] < self.height)
            ok = status.reshape(-1).astype(bool) & status_back.reshape(-1).astype(bool) & returns & inside
            self.points[idx] = moved
            self.alive[idx[~ok]] = False
        self.previous = grey
        alive = np.flatnonzero(self.alive)
        survived = len(alive) / len(self.start)
        if len(alive) == 0:
            return 0.0
        flow = float(np.median(np.linalg.norm(self.points[alive] - self.start[alive], axis=1)))
        return float(min(survived, max(0.0, 1.0 - flow / self.width)))


def select_by_overlap(greys: np.ndarray, values: np.ndarray, blurred: np.ndarray, fps: float,
                      threshold: float) -> list[Kept]:
    """The frames kept at one overlap threshold (see the module docstring)."""
    kept: list[Kept] = []
    tracker = None
    last_sharp, last_overlap = None, 1.0
    for i in range(len(greys)):
        grey = np.asarray(greys[i])
        if tracker is None:
            if blurred[i]:
                continue
            kept.append(Kept(i, i / fps, "first", float(values[i]), None))
            tracker = _Tracker(grey)
            last_sharp = i
            continue
        overlap = tracker.overlap(grey)
        if blurred[i]:
            continue
        last_sharp, last_overlap = i, overlap
        if overlap < threshold:
            kept.append(Kept(i, i / fps, "overlap", float(values[i]), round(overlap, 4)))
            tracker = _Tracker(grey)
            last_overlap = 1.0
    # The sequence ends at its last sharp frame, unless the view has not moved since the last kept one.
    if last_sharp is not None and kept and kept[-1].index != last_sharp and last_overlap < LAST_OVERLAP:
        kept.append(Kept(last_sharp, last_sharp / fps, "last", float(values[last_sharp]), round(last_overlap, 4)))
    return kept


def select_by_spacing(values: np.ndarray, blurred: np.ndarray, fps: float, every_s: float) -> list[Kept]:
    """One frame per ``every_s`` seconds: the sharpest of each window that is not blurred (the sharpest
    of all its frames where every one is)."""
    kept: list[Kept] = []
    windows = (np.arange(len(values)) / fps // every_s).astype(int)
    for window in np.unique(windows):
        members = np.flatnonzero(windows == window)
        pool = members[~blurred[members]] if (~blurred[members]).any() else members
        best = int(pool[np.argmax(values[pool])])
        kept.append(Kept(best, best / fps, "first" if not kept else "spacing", float(values[best]), None))
    return kept


def select(greys: np.ndarray, values: np.ndarray, fps: float, size: tuple[int, int],
           opts: SelectOptions) -> Selection:
    blurred = blurred_frames(values, opts.blur_window, opts.blur_ratio)
    if opts.every_s is not None:
        kept = select_by_spacing(values, blurred, fps, opts.every_s)
        return Selection(kept, fps, len(values), int(blurred.sum()), None, size)
    threshold = opts.threshold
    kept = select_by_overlap(greys, values, blurred, fps, threshold)
    if opts.target is not None:
        # More frames at a higher threshold (a frame is kept at a higher overlap). Bisect, and keep the
        # threshold whose count is nearest the target (the higher one on a tie).
        lo, hi = 0.0, 1.0
        best = (abs(len(kept) - opts.target), -threshold, kept)
        for _ in range(BISECTION_STEPS):
            if len(kept) == opts.target:
                break
            if len(kept) < opts.target:
                lo = threshold
            else:
                hi = threshold
            threshold = 0.5 * (lo + hi)
            kept = select_by_overlap(greys, values, blurred, fps, threshold)
            best = min(best, (abs(len(kept) - opts.target), -threshold, kept), key=lambda b: b[:2])
        _, neg, kept = best
        threshold = -neg
    return Selection(kept, fps, len(values), int(blurred.sum()), round(threshold, 6), size)


# ------------------------------------------------------------------------------------------ writing


def write_frames(path: Path, indices: list[int], out: Path) -> list[str]:
    """Decode the video again and write the frames at ``indices`` as PNGs into ``out``; returns their names."""
    import cv2

    wanted = set(indices)
    names = []
    cap = _open(path)
    try:
        index, last = 0, max(wanted, default=-1)
        while index <= last:
            if not cap.grab():  # grab without converting: only the chosen frames are retrieved
                break
            if index in wanted:
                ok, frame = cap.retrieve()
                if not ok:
                    raise UserError(f"frame {index} decoded in the first pass but not in the second", path)
                ok, png = cv2.imencode(".png", frame)
                if not ok:
                    raise UserError(f"frame {index} could not be encoded as PNG", path)
                (out / frame_name(index)).write_bytes(png.tobytes())
                names.append(frame_name(index))
            index += 1
    finally:
        cap.release()
    if len(names) != len(wanted):
        raise UserError(f"only {len(names)} of the {len(wanted)} chosen frames decoded again", path)
    return names


def extract(path: Path, out: Path, opts: SelectOptions) -> Selection:
    """Choose frames of the video at ``path`` and write them into the folder ``out`` (which must exist)."""
    out = Path(out)
    scratch = out / ".analysis.u8"
    try:
        values, greys, size = analyse(path, scratch, opts.analysis_width)
        fps = frame_rate(path)
        selection = select(greys, values, fps, size, opts)
        del greys
    finally:
        scratch.unlink(missing_ok=True)
    write_frames(path, [k.index for k in selection.kept], out)
    return selection
