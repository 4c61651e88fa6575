"""Stage `synth`: render a synthetic scene in fog or water, with its ground truth, into a scene folder.

    OUT/images/<name>.png           what the camera sees (8-bit sRGB-free linear values, noise included)
    OUT/sparse/0/                   COLMAP text model: PINHOLE camera, true world-to-camera poses, tracks
    OUT/gt/clean/<name>.png         medium-free radiance J
    OUT/gt/depth/<name>.npy         float32 camera z-depth [H, W], inf where the ray hits nothing
    OUT/gt/transmission/<name>.npy  float32 [H, W, 3] transmittance
    OUT/gt/inscatter/<name>.npy     float32 [H, W, 3] in-scattered light S = I − J t (``inscatter``), so that
                                    the photo inverted with the true medium, (I − S) / t, is the oracle
    OUT/gt/medium.json              preset, airlight and every medium parameter
    OUT/gt/exposure.json            per-view RGB gains on images/ (``exposure_jitter`` > 0 only)
    OUT/metadata.json               every parameter, seeds, scene radius, versions

The same config gives byte-identical files (no time stamps or absolute paths are written). ``noise_seed``
changes only images/ (and its own entry in metadata.json).

``exposure_jitter`` S models a camera that changes exposure and white balance between photos: each
view's photo (not gt/clean) is multiplied by an RGB gain exp(N(0, S²)) per channel before the sensor
noise, drawn from its own generator (seeded by ``noise_seed``), so that the noise is the same with and
without it. The gains go to gt/exposure.json; with S = 0 nothing changes, metadata.json included.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from . import __version__
from .common import atomic
from .common.console import info, progress
from .common.errors import UserError

PRESETS = ("clear", "fog", "underwater")
PHASES = ("hg", "sggx")
GT_MODES = ("all", "test")
FORMAT_VERSION = 1

Vec3 = tuple[float, float, float]

# Medium parameters left as None take these per-preset values (the resolved values are recorded).
PRESET_DEFAULTS: dict[str, dict[str, object]] = {
    "clear": {},
    "fog": {
        "density": 0.06, "height_scale": 2.0, "airlight": (0.72, 0.75, 0.80), "sun_scatter": 2.0,
        "phase": "hg", "hg_g": 0.6, "sggx": (1.0, 1.0, 0.3, 0.0, 0.0, 0.0), "march_steps": 32, "far": 40.0,
    },
    "underwater": {
        "beta_d": (0.25, 0.09, 0.07), "beta_b": (0.30, 0.15, 0.12), "veil": (0.05, 0.22, 0.30),
        "sun_scatter": 0.05, "phase": "hg", "hg_g": 0.8, "sggx": (1.0, 1.0, 0.3, 0.0, 0.0, 0.0),
    },
}
FOG_ONLY = ("density", "height_scale", "airlight", "march_steps", "far")
WATER_ONLY = ("beta_d", "beta_b", "veil")
MEDIUM_KEYS = ("density", "height_scale", "airlight", "beta_d", "beta_b", "veil", "sun_scatter", "phase",
               "hg_g", "sggx", "march_steps", "far")


@dataclass
class SynthConfig:
    out: Path
    preset: str = "fog"
    views: int = 24
    size: tuple[int, int] = (200, 150)           # (width, height)
    fov: float = 60.0                            # horizontal field of view, degrees
    orbit_radius: float = 6.0                    # horizontal distance of the cameras from look_at
    orbit_height: float = 3.2                    # camera height above the ground (z)
    arc: float = 100.0                           # degrees spanned by the cameras (≥ 360: full orbit)
    arc_center: float = -90.0                    # azimuth of the middle camera, degrees (−90: at −y)
    height_wobble: float = 0.4                   # ± smooth variation of the camera height along the arc
    look_at: Vec3 = (0.0, 0.5, 0.3)
    sun_dir: Vec3 = (0.3, 0.6, 0.75)             # toward the sun (normalised)
    sun_color: Vec3 = (0.65, 0.63, 0.60)
    ambient: Vec3 = (0.33, 0.35, 0.38)
    sky: Vec3 = (0.62, 0.72, 0.86)               # clean radiance of rays that hit nothing
    ground_half: float = 7.0                     # the ground plane reaches this far from the centre
    # medium (None: the preset's default)
    density: Optional[float] = None              # fog σ0 at z = 0, per scene unit
    height_scale: Optional[float] = None         # fog H
    airlight: Optional[Vec3] = None              # fog A
    beta_d: Optional[Vec3] = None                # water attenuation per channel
    beta_b: Optional[Vec3] = None                # water back-scatter per channel
    veil: Optional[Vec3] = None                  # water veiling light B
    sun_scatter: Optional[float] = None          # weight of single-scattered sunlight (0: none)
    phase: Optional[str] = None                  # "hg" | "sggx"
    hg_g: Optional[float] = None
    sggx: Optional[tuple[float, float, float, float, float, float]] = None  # S11 S22 S33 S12 S13 S23
    march_steps: Optional[int] = None            # fog: samples along each ray for the sun term
    far: Optional[float] = None                  # fog: far bound for background rays
    # outputs
    gt: str = "all"                              # "all" | "test": depth/transmission for test views only
    inscatter: bool = False                      # also write gt/inscatter/ for the views with gt depth
    num_points: int = 1500                       # surface points in sparse/0
    seed: int = 0                                # draws the surface points
    noise_std: float = 0.0                       # Gaussian sensor noise on images/, in [0, 1] units
    noise_seed: int = 0
    exposure_jitter: float = 0.0                 # per-view RGB gain exp(N(0, S^2)) on images/ only
    chunk: int = 32768                           # rays per batch (memory only; output does not depend on it)
    overwrite: bool = False


def resolve_medium(cfg: SynthConfig) -> dict[str, object]:
    """The preset's medium parameters with the config's overrides; rejects options of another medium."""
    if cfg.preset not in PRESETS:
        raise UserError(f"unknown preset '{cfg.preset}' (choose {', '.join(PRESETS)})")
    defaults = PRESET_DEFAULTS[cfg.preset]
    resolved: dict[str, object] = {}
    for key in MEDIUM_KEYS:
        value = getattr(cfg, key)
        if value is not None and key not in defaults:
            where = "fog" if key in FOG_ONLY else "underwater" if key in WATER_ONLY else "fog and underwater"
            raise UserError(f"--{key.replace('_', '-')} applies to --preset {where}, not {cfg.preset}")
        if key in defaults:
            resolved[key] = value if value is not None else defaults[key]
    for key in ("airlight", "beta_d", "beta_b", "veil", "sggx"):
        if key in resolved:
            resolved[key] = tuple(float(x) for x in resolved[key])  # type: ignore[union-attr]
    return resolved


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise UserError(message)


def _nonneg(name: str, values) -> None:
    values = values if isinstance(values, (tuple, list)) else (values,)
    _check(all(math.isfinite(v) and v >= 0 for v in values), f"--{name} must be ≥ 0 (got {_fmt(values)})")


def _fmt(values) -> str:
    return ",".join(f"{v:g}" for v in values)


def validate(cfg: SynthConfig) -> dict[str, object]:
    """Check every option; returns the resolved medium parameters. Raises a one-line UserError."""
    medium = resolve_medium(cfg)
    _check(cfg.views >= 1, f"--views must be at least 1 (got {cfg.views})")
    _check(len(cfg.size) == 2 and min(cfg.size) >= 8, f"--size must be at least 8x8 (got {cfg.size[0]}x{cfg.size[1]})")
    _check(0 < cfg.fov < 170, f"--fov must be in (0, 170) degrees (got {cfg.fov:g})")
    _check(cfg.orbit_radius > 0, f"--orbit-radius must be > 0 (got {cfg.orbit_radius:g})")
    _check(cfg.orbit_height - cfg.height_wobble > 0.05, "--orbit-height minus --height-wobble must stay above the ground")
    _check(0 < cfg.arc, f"--arc must be > 0 degrees (got {cfg.arc:g})")
    _check(cfg.ground_half > 0, f"--ground-half must be > 0 (got {cfg.ground_half:g})")
    _check(np.linalg.norm(cfg.sun_dir) > 0, "--sun-dir must not be zero")
    for name in ("sun_color", "ambient", "sky"):
        _nonneg(name.replace("_", "-"), getattr(cfg, name))
    if "density" in medium:
        _nonneg("density", medium["density"])
        _check(medium["height_scale"] > 0, f"--height-scale must be > 0 (got {medium['height_scale']:g})")
        _nonneg("airlight", medium["airlight"])
        _check(medium["march_steps"] >= 1, f"--march-steps must be at least 1 (got {medium['march_steps']})")
        _check(medium["far"] > 0, f"--far must be > 0 (got {medium['far']:g})")
    for key in ("beta_d", "beta_b", "veil"):
        if key in medium:
            _nonneg(key.replace("_", "-"), medium[key])
    if "phase" in medium:
        _nonneg("sun-scatter", medium["sun_scatter"])
        _check(medium["phase"] in PHASES, f"unknown --phase '{medium['phase']}' (choose hg or sggx)")
        _check(-1 < medium["hg_g"] < 1, f"--hg-g must be in (-1, 1) (got {medium['hg_g']:g})")
        from .synth.media import sggx_matrix

        _check(len(medium["sggx"]) == 6, "--sggx takes six numbers: S11,S22,S33,S12,S13,S23")
        eig = np.linalg.eigvalsh(sggx_matrix(medium["sggx"]))
        _check(bool(eig.min() > 0), f"--sggx must be symmetric positive definite (got {_fmt(medium['sggx'])})")
    _check(cfg.gt in GT_MODES, f"unknown --gt '{cfg.gt}' (choose all or test)")
    _check(cfg.num_points >= 0, f"--num-points must be ≥ 0 (got {cfg.num_points})")
    _nonneg("noise-std", cfg.noise_std)
    _nonneg("exposure-jitter", cfg.exposure_jitter)
    _check(cfg.chunk >= 1, f"--chunk must be at least 1 (got {cfg.chunk})")
    return medium


def build_medium(preset: str, medium: dict[str, object]):
    from .synth.media import ClearMedium, FogMedium, PhaseFunction, UnderwaterMedium

    if preset == "clear":
        return ClearMedium()
    phase = PhaseFunction(str(medium["phase"]), float(medium["hg_g"]), tuple(medium["sggx"]))  # type: ignore[arg-type]
    if preset == "fog":
        return FogMedium(float(medium["density"]), float(medium["height_scale"]), medium["airlight"],  # type: ignore[arg-type]
                         float(medium["sun_scatter"]), phase, int(medium["march_steps"]), float(medium["far"]))
    return UnderwaterMedium(medium["beta_d"], medium["beta_b"], medium["veil"],  # type: ignore[arg-type]
                            float(medium["sun_scatter"]), phase)


def build_cameras(cfg: SynthConfig):
    from .synth.cameras import arc_cameras

    width, height = cfg.size
    return arc_cameras(cfg.views, width, height, cfg.fov, cfg.orbit_radius, cfg.orbit_height, cfg.arc,
                       cfg.arc_center, cfg.height_wobble, cfg.look_at)


def build_lighting(cfg: SynthConfig):
    from .synth.render import Lighting

    sun = np.asarray(cfg.sun_dir, float)
    sun = sun / np.linalg.norm(sun)
    return Lighting(tuple(float(x) for x in sun), cfg.sun_color, cfg.ambient, cfg.sky)


def test_view_indices(n_views: int) -> list[int]:
    from .scene.dataset import test_indices

    return test_indices(n_views)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError("exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise UserError("exists and is not empty (use --overwrite to replace it)", out)
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"cannot create it: {parent} is not a folder", out)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"cannot write here (no permission in {parent})", out)


def _to_u8(image: np.ndarray) -> np.ndarray:
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def _write_png(path: Path, rgb_u8: np.ndarray) -> None:
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb_u8[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise OSError(f"PNG encoding failed for {path.name}")
    atomic.write_bytes(path, data.tobytes())


def _write_npy(path: Path, array: np.ndarray) -> None:
    with atomic.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, array, allow_pickle=False)


def _versions() -> dict[str, str]:
    import cv2
    import skimage

    return {"scatter_recon": __version__, "numpy": np.__version__, "scikit_image": skimage.__version__,
            "opencv": cv2.__version__}


def config_record(cfg: SynthConfig, medium: dict[str, object]) -> dict[str, object]:
    """Every parameter that shapes the output (the output path and write options left out)."""
    record = dataclasses.asdict(cfg)
    for key in ("out", "overwrite", "chunk"):
        record.pop(key)
    if not cfg.exposure_jitter:
        record.pop("exposure_jitter")  # scenes without it keep the metadata they had before it existed
    record.update({k: medium.get(k) for k in MEDIUM_KEYS})  # resolved values; None: not used by this preset
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in record.items()}


def run(cfg: SynthConfig) -> Path:
    """Render the scene and write OUT (through a staging folder swapped in at the end). Returns OUT."""
    from .synth.colmap_text import track_points, write_model
    from .synth.render import render_view
    from .synth.scene import default_scene

    medium_params = validate(cfg)
    out = Path(cfg.out)
    _check_out(out, cfg.overwrite)
    try:
        staging = atomic.new_staging_dir(out)
    except OSError as exc:
        raise UserError(f"cannot write here ({exc.strerror or exc})", out) from None

    try:
        scene = default_scene(cfg.ground_half)
        cameras = build_cameras(cfg)
        lighting = build_lighting(cfg)
        medium = build_medium(cfg.preset, medium_params)
        test_views = test_view_indices(len(cameras))
        gt_views = set(range(len(cameras))) if cfg.gt == "all" else set(test_views)
        noise_rng = np.random.default_rng(cfg.noise_seed)
        exposure_rng = np.random.default_rng([cfg.noise_seed, 1])
        gains: dict[str, list[float]] = {}
        depths, cleans = [], []
        with progress() as bar:
            task = bar.add_task(f"synth {cfg.preset}", total=len(cameras))
            for i, cam in enumerate(cameras):
                view = render_view(scene, lighting, cam, medium, chunk=cfg.chunk)
                observed = view.observed
                if cfg.exposure_jitter > 0:
                    gain = np.exp(exposure_rng.normal(0.0, cfg.exposure_jitter, 3)).astype(np.float32)
                    gains[cam.name] = [float(g) for g in gain]
                    observed = observed * gain
                if cfg.noise_std > 0:
                    observed = observed + noise_rng.normal(0.0, cfg.noise_std, observed.shape).astype(np.float32)
                stem = Path(cam.name).stem
                _write_png(staging / "images" / cam.name, _to_u8(observed))
                _write_png(staging / "gt" / "clean" / cam.name, _to_u8(view.clean))
                if i in gt_views:
                    _write_npy(staging / "gt" / "depth" / f"{stem}.npy", view.depth.astype(np.float32))
                    _write_npy(staging / "gt" / "transmission" / f"{stem}.npy", view.transmittance.astype(np.float32))
                    if cfg.inscatter:
                        _write_npy(staging / "gt" / "inscatter" / f"{stem}.npy", view.inscatter.astype(np.float32))
                depths.append(view.depth)
                cleans.append(view.clean)
                bar.advance(task)
        points = track_points(scene, cameras, depths, cleans, np.random.default_rng(cfg.seed), cfg.num_points)
        write_model(staging / "sparse" / "0", cameras, points)

        medium_record = {"preset": cfg.preset, "airlight": list(medium.airlight),
                         **{k: (list(v) if isinstance(v, tuple) else v) for k, v in medium_params.items() if k != "airlight"}}
        medium_record["transmission"] = {
            "clear": "1 everywhere",
            "fog": "exp(-integral of sigma0*exp(-z/H) along the ray to the surface, or to `far` for background rays)",
            "underwater": "exp(-beta_d * range); 0 for background rays",
        }[cfg.preset]
        atomic.write_json(staging / "gt" / "medium.json", medium_record)
        if gains:
            atomic.write_json(staging / "gt" / "exposure.json", {
                "exposure_jitter": cfg.exposure_jitter, "model": "images = clip(gain * observed + noise), per RGB channel",
                "gains": gains})

        centers = np.stack([c.center for c in cameras])
        spread = float(np.linalg.norm(centers - centers.mean(axis=0), axis=1).max())
        names = [c.name for c in cameras]
        atomic.write_json(staging / "metadata.json", {
            "format_version": FORMAT_VERSION,
            "generator": "scatter-recon synth",
            "versions": _versions(),
            "config": config_record(cfg, medium_params),
            "seeds": {"seed": cfg.seed, "noise_seed": cfg.noise_seed},
            "scene_center": list(scene.center),
            "scene_radius": scene.radius,
            "camera_spread": spread,
            "conventions": {
                "world": "z up, ground plane z = 0",
                "poses": "COLMAP world-to-camera, OpenCV axes (x right, y down, z forward)",
                "pixels": "pixel (col, row) centre at (col + 0.5, row + 0.5)",
                "depth": "camera-space z, inf where the ray hits nothing",
                "images": "linear radiance in [0, 1] quantised to 8 bits, no gamma",
            },
            "images": names,
            "test_images": [names[i] for i in test_views],
            "gt_depth_transmission_images": [names[i] for i in sorted(gt_views)],
            "num_points": len(points),
            "mean_track_length": (sum(len(p.track) for p in points) / len(points)) if points else 0.0,
            "scene": scene.describe(),
        })
        atomic.replace_dir(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    info(f"[green]synth[/green]: {len(cameras)} views, {len(points)} tracked points → {out}")
    return out
