"""Captures as users bring them, turned into the folder of photos calibrate reads.

    a folder of photos (JPEG, PNG, ...)  used as it is
    a video file                         its chosen frames: WORK/frames/frame_<index>.png (video_frames)
    a folder of camera RAW files         their sRGB-encoded 8-bit copies: WORK/developed/<stem>.png (io.raw)

Each conversion is a recorded step of its own (``manifest.json``, skipped when the video or the RAW files
and the options are unchanged), so a calibrate that re-runs for another reason does not decode again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..common import atomic
from ..common.console import info, progress, warn
from ..common.errors import UserError
from ..common.stage import StageContext, run_stage
from ..io import raw
from ..io.images import IMAGE_SUFFIXES
from . import video_frames

FRAMES_DIR = "frames"
DEVELOPED_DIR = "developed"


@dataclass(frozen=True)
class Prepared:
    images: Path  # the folder calibrate reads
    kind: str  # folder | video | raw
    record: dict | None  # what the conversion did, for calibrate's report (None for a folder)


@dataclass
class FramesConfig:
    video: Path
    work: Path
    target: int | None = None
    every_s: float | None = None
    threshold: float = video_frames.OVERLAP
    blur_window: int = video_frames.BLUR_WINDOW
    blur_ratio: float = video_frames.BLUR_RATIO
    analysis_width: int = video_frames.ANALYSIS_WIDTH
    force: bool = False


@dataclass
class DevelopConfig:
    raw_dir: Path
    work: Path
    encoding: str = raw.ENCODING
    force: bool = False


def kind_of(images: Path) -> str:
    """folder, video or raw; a UserError for anything else."""
    images = Path(images)
    if images.is_file():
        if images.suffix.lower() in video_frames.VIDEO_SUFFIXES:
            return "video"
        raise UserError(f"not a folder of photos nor a video (videos: {', '.join(video_frames.VIDEO_SUFFIXES)})",
                        images)
    if images.is_dir() and raw.list_raw(images):
        return "raw"
    return "folder"


def check_options(images: Path, target: int | None, every_s: float | None) -> None:
    if (target is not None or every_s is not None) and kind_of(images) != "video":
        raise UserError("--frames and --every choose frames of a video; this is not a video file", images)
    if target is not None and every_s is not None:
        raise UserError("--frames and --every both choose how many frames; give one")
    if target is not None and target < 3:
        raise UserError(f"--frames must be at least 3, got {target}")
    if every_s is not None and not every_s > 0:
        raise UserError(f"--every must be a positive number of seconds, got {every_s}")


def prepare(images: Path, work: Path, *, target: int | None = None, every_s: float | None = None,
            force: bool = False) -> Prepared:
    """The image folder for ``images`` (see the module docstring)."""
    check_options(images, target, every_s)
    kind = kind_of(images)
    if kind == "video":
        cfg = FramesConfig(video=Path(images), work=Path(work), target=target, every_s=every_s, force=force)
        out = extract_frames(cfg)
        return Prepared(out, kind, atomic.read_json(out / "frames.json"))
    if kind == "raw":
        out = develop_raw(DevelopConfig(raw_dir=Path(images), work=Path(work), force=force))
        return Prepared(out, kind, atomic.read_json(out / "developed.json"))
    return Prepared(Path(images), kind, None)


def extract_frames(cfg: FramesConfig) -> Path:
    """WORK/frames/: the chosen frames and ``frames.json`` (each kept frame's index, time and reason)."""
    opts = video_frames.SelectOptions(target=cfg.target, every_s=cfg.every_s, threshold=cfg.threshold,
                                      blur_window=cfg.blur_window, blur_ratio=cfg.blur_ratio,
                                      analysis_width=cfg.analysis_width)

    def body(ctx: StageContext) -> None:
        with ctx.timed("select_and_write"):
            selection = video_frames.extract(cfg.video, ctx.staging, opts)
        record = {"source": str(Path(cfg.video).resolve()), **selection.record()}
        atomic.write_json(ctx.staging / "frames.json", record)
        ctx.outputs.update({"frames": "frame_*.png", "record": "frames.json"})
        ctx.extra["summary"] = {"kept": len(selection.kept), "decoded": selection.decoded}
        reasons = {}
        for kept in selection.kept:
            reasons[kept.reason] = reasons.get(kept.reason, 0) + 1
        info(f"frames: kept {len(selection.kept)} of {selection.decoded} frames "
             f"({', '.join(f'{n} {r}' for r, n in reasons.items())}; {selection.blurred} blurred)")

    return run_stage(Path(cfg.work) / FRAMES_DIR, "frames", {"video": cfg.video}, cfg, body, force=cfg.force)


def develop_raw(cfg: DevelopConfig) -> Path:
    """WORK/developed/: each RAW photo as an sRGB-encoded 8-bit PNG, and ``developed.json``."""
    names = raw.list_raw(cfg.raw_dir)
    others = sorted(p.name for p in Path(cfg.raw_dir).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def body(ctx: StageContext) -> None:
        if others:
            warn(f"{cfg.raw_dir}: {len(others)} non-RAW photo(s) beside the RAW files are not used")
        with ctx.timed("develop"), progress() as bar:
            task = bar.add_task("develop RAW photos", total=len(names))
            written = raw.develop(cfg.raw_dir, names, ctx.staging, lambda: bar.advance(task))
        record = {"source": str(Path(cfg.raw_dir).resolve()), "encoding": cfg.encoding,
                  "decode": "rawpy postprocess(gamma=(1, 1), no_auto_bright=True, use_camera_wb=True, "
                            "output_bps=16) / 65535: linear, camera white balance, no tone curve",
                  "photos": dict(zip(names, written)), "not_used": others}
        atomic.write_json(ctx.staging / "developed.json", record)
        ctx.outputs.update({"images": "*.png", "record": "developed.json"})

    return run_stage(Path(cfg.work) / DEVELOPED_DIR, "develop", {"raw": cfg.raw_dir}, cfg, body, force=cfg.force)
