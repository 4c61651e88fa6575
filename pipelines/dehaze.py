"""Stage `dehaze`: single-image haze-lines on every photo of a folder (see pipelines.hazelines).

Writes ``OUT/``::

    restored/<stem>.png          the restored image J, 8-bit
    transmission/<stem>.npy      float32 [H, W, 3] transmission in [t_min, 1] (fog: equal channels)
    transmission/<stem>.png      the same as an 8-bit picture (255 = clear)
    airlight.json                {image name: [r, g, b]} in [0, 1] (water: the veiling light)
    manifest.json                inputs, config, outputs, timings, per-image statistics

Pixels are decoded to linear light (SPEC §1a: ``--encoding``, auto = what a synth scene's metadata.json beside
the folder says, else sRGB), the haze-lines model is solved there, and the restored image is encoded back
the same way. The airlight is in linear light.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common import atomic
from .common.console import info, progress, warn
from .common.errors import UserError
from .common.media import MEDIA
from .common.stage import StageContext, run_stage
from .io.encoding import decode_table, encode
from .io.images import IMAGE_SUFFIXES, check_images, list_images, read_image
from .scene.dataset import choose_encoding



@dataclass
class DehazeConfig:
    images: Path  # a folder of photos, or one photo
    out: Path
    medium: str = "fog"
    t_min: float = 0.1
    skip_bad: bool = False
    force: bool = False
    encoding: str = "auto"  # srgb | linear | auto (a synth scene's metadata.json beside the folder, else srgb)


def run(cfg: DehazeConfig) -> Path:
    """Run (or skip) the stage; returns ``OUT``."""
    if cfg.medium not in MEDIA:
        raise UserError(f"unknown medium {cfg.medium!r}; choose fog or water")
    if not 0.0 < cfg.t_min < 1.0:
        raise UserError(f"--t-min must be in (0, 1), got {cfg.t_min}")
    folder, names = _inputs(Path(cfg.images))
    encoding, _ = choose_encoding(cfg.encoding, folder)
    stems: dict[str, str] = {}
    for name in names:
        other = stems.setdefault(Path(name).stem, name)
        if other != name:
            raise UserError(f"{other} and {name} would write the same output files; rename one", folder)

    def body(ctx: StageContext) -> None:
        from pipelines.hazelines import dehaze_image

        good, bad = check_images(folder, names, cfg.skip_bad)
        for name in bad:
            warn(f"{folder / name}: unreadable image, skipped (--skip-bad)")
        if not good:
            raise UserError("no readable images", folder)
        (ctx.staging / "restored").mkdir()
        (ctx.staging / "transmission").mkdir()
        airlight: dict[str, list[float]] = {}
        per_image: dict[str, dict] = {}
        with ctx.timed("dehaze"), progress() as bar:
            task = bar.add_task(f"dehaze ({cfg.medium})", total=len(good))
            for name in good:
                image = decode_table(encoding)[read_image(folder / name)]  # linear light
                result = dehaze_image(image, medium=cfg.medium, t_min=cfg.t_min)
                stem = Path(name).stem
                _write_png(ctx.staging / "restored" / f"{stem}.png", encode(result.restored, encoding))
                np.save(ctx.staging / "transmission" / f"{stem}.npy", result.transmission.astype(np.float32))
                _write_png(ctx.staging / "transmission" / f"{stem}.png", result.transmission)
                airlight[name] = [round(float(v), 6) for v in result.airlight]
                per_image[name] = _summary(result)
                bar.update(task, advance=1, stats=f"{name}: A = {_rgb(result.airlight)}")
        atomic.write_json(ctx.staging / "airlight.json", airlight)
        ctx.outputs.update({"restored": "restored", "transmission": "transmission", "airlight": "airlight.json"})
        ctx.extra.update({"images": len(good), "skipped_unreadable": bad, "per_image": per_image,
                          "encoding": encoding})

    out = run_stage(Path(cfg.out), "dehaze", {"images": Path(cfg.images)}, cfg, body, force=cfg.force)
    info(f"dehaze: outputs in {out} (restored/, transmission/, airlight.json)")
    return out


def _inputs(images: Path) -> tuple[Path, list[str]]:
    """(folder, image names): a folder as calibrate reads it, or a single image file."""
    if images.is_file():
        if images.suffix.lower() not in IMAGE_SUFFIXES:
            raise UserError(f"not an image file (expected one of {', '.join(IMAGE_SUFFIXES)})", images)
        return images.parent, [images.name]
    return images, list_images(images)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    pixels = np.clip(np.rint(np.asarray(rgb, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(pixels[:, :, ::-1]))
    if not ok:
        raise UserError("could not encode PNG", path)
    path.write_bytes(data.tobytes())


def _summary(result) -> dict:
    t = result.transmission
    summary = {
        "airlight": [round(float(v), 6) for v in result.airlight],
        "transmission_mean": [round(float(v), 4) for v in t.reshape(-1, 3).mean(axis=0)],
        "seconds": round(result.stats.get("airlight_s", 0.0) + result.stats.get("transmission_s", 0.0), 3),
    }
    if result.beta_ratios is not None:
        summary["water_type"] = result.water_type
        summary["beta_ratios"] = [round(float(v), 4) for v in result.beta_ratios]  # β_R/β_B, β_G/β_B
    return summary


def _rgb(values) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in values) + ")"
