"""Stage `synth`: a scene in fog or water with its ground truth, written into a scene folder.

Three sources of the photos, one layout:

- the project's own ray caster (``--renderer raycast``, the default): single scattering, one airlight;
- Mitsuba 3's volumetric path tracer (``--renderer mitsuba``, `synth/physical.py`): multiple scattering,
  Henyey–Greenstein phase, a sun and a sky, the same objects and cameras; an independent renderer's physics;
- a calibrated clear capture and a run trained on it (``--over WORK --run NAME``, `synth/over.py`): each
  undistorted photo J, with the run's depth, becomes I = J t + A (1 − t) (fog) or SeaThru's
  I = J e^{−β_D z} + B (1 − e^{−β_B z}) (water); the clean truth is the photo itself and the capture's
  poses and points are the true ones. A benchmark from the user's own photos.

    OUT/images/<name>.png           what the camera sees (8-bit sRGB-free linear values, noise included)
    OUT/sparse/0/                   COLMAP text model: PINHOLE camera(s), true world-to-camera poses, tracks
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
from .io import encoding as encodings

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
RENDERERS = ("raycast", "mitsuba")
# Mitsuba's media are physical: the airlight, the veil and the sun's in-scatter come out of the albedo, the
# phase function and the lights, so they are not options there. Fog: σ(z) = σ0 e^{−z/H} (homogeneous
# without --height-scale), grey; water: one extinction per channel (--beta-d), direct and back-scatter alike.
MITSUBA_DEFAULTS: dict[str, dict[str, object]] = {
    "clear": {},
    "fog": {"density": 0.06, "height_scale": None, "albedo": (0.9, 0.9, 0.9), "hg_g": 0.7, "far": 40.0},
    "underwater": {"beta_d": (0.3, 0.12, 0.08), "albedo": (0.5, 0.75, 0.8), "hg_g": 0.8},
}
# --over: a homogeneous medium laid on real photos with a run's depth (fog with an optional sun term).
# Extinctions are per unit of the capture's own frame; --transmission sets them from the photos instead.
OVER_DEFAULTS: dict[str, dict[str, object]] = {
    "fog": {"density": None, "airlight": (0.8, 0.8, 0.82), "sun_scatter": 0.0, "hg_g": 0.6},
    "underwater": {"beta_d": (0.3, 0.12, 0.08), "beta_b": (0.25, 0.11, 0.07), "veil": (0.05, 0.35, 0.45)},
}
OVER_TRANSMISSION = 0.35  # --over without an extinction: the median transmission of the photos' pixels
DEFAULT_SIZE = (200, 150)


@dataclass
class SynthConfig:
    out: Path
    preset: str = "fog"
    views: int = 24                              # --over: this many of the capture's photos (0: all)
    size: Optional[tuple[int, int]] = None       # (width, height); None: DEFAULT_SIZE (--over: the run's)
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
    # the source of the photos: the ray caster, Mitsuba 3, or a clear capture with a trained run
    renderer: str = "raycast"                    # "raycast" | "mitsuba"
    albedo: Optional[Vec3] = None                # mitsuba: the medium's single-scattering albedo
    spp: int = 256                               # mitsuba: samples per pixel
    max_depth: int = 32                          # mitsuba: longest light path (scattering events + bounces)
    over: Optional[Path] = None                  # a workspace with calibrate and a run trained on clear photos
    run: Optional[str] = None                    # --over: the run whose depth lays the medium
    transmission: Optional[float] = None         # --over: the extinction giving this median transmission
    # how images/ and gt/clean/ store the linear light rendered (SPEC §1a): "linear" | "srgb";
    # None: linear, or with --over the capture's own encoding (its photos are decoded, the medium laid on
    # in linear light, and the result encoded back as the camera did)
    encoding: Optional[str] = None

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.size) if self.size is not None else DEFAULT_SIZE


def resolve_medium(cfg: SynthConfig) -> dict[str, object]:
    """The preset's medium parameters with the config's overrides (for the config's source of photos);
    rejects options of another medium or another source."""
    if cfg.preset not in PRESETS:
        raise UserError(f"unknown preset '{cfg.preset}' (choose {', '.join(PRESETS)})")
    if cfg.renderer not in RENDERERS:
        raise UserError(f"unknown --renderer '{cfg.renderer}' (choose {', '.join(RENDERERS)})")
    if cfg.over is not None:
        if cfg.preset == "clear":
            raise UserError("--over lays a medium on clear photos: --preset fog or underwater")
        source, table = "--over", OVER_DEFAULTS
    elif cfg.renderer == "mitsuba":
        source, table = "--renderer mitsuba", MITSUBA_DEFAULTS
    else:
        source, table = None, PRESET_DEFAULTS
    defaults = table[cfg.preset]
    resolved: dict[str, object] = {}
    for key in (*MEDIUM_KEYS, "albedo"):
        value = getattr(cfg, key)
        if value is not None and key not in defaults:
            flag = f"--{key.replace('_', '-')}"
            if source is not None and key in PRESET_DEFAULTS[cfg.preset]:
                raise UserError(f"{flag} does not apply with {source} (its medium is given by "
                                f"{', '.join('--' + k.replace('_', '-') for k in defaults)})")
            if key == "albedo" and source is None:
                raise UserError("--albedo applies to --renderer mitsuba")
            where = "fog" if key in FOG_ONLY else "underwater" if key in WATER_ONLY else "fog and underwater"
            raise UserError(f"{flag} applies to --preset {where}, not {cfg.preset}")
        if key in defaults:
            resolved[key] = value if value is not None else defaults[key]
    for key in ("airlight", "beta_d", "beta_b", "veil", "sggx", "albedo"):
        if resolved.get(key) is not None:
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
    _check(cfg.views >= (0 if cfg.over is not None else 1), f"--views must be at least 1 (got {cfg.views})")
    if cfg.over is not None:
        _check(cfg.size is None, "--size does not apply with --over: the photos keep the run's size")
        _check(cfg.run is None or bool(str(cfg.run).strip()), "--run must name a run")
        if cfg.transmission is not None:
            _check(0 < cfg.transmission < 1, f"--transmission must be in (0, 1) (got {cfg.transmission:g})")
            _check(medium.get("density") is None, "--transmission and --density both set the extinction: give one")
    else:
        _check(cfg.run is None and cfg.transmission is None, "--run and --transmission apply with --over")
        size = cfg.image_size
        _check(len(size) == 2 and min(size) >= 8, f"--size must be at least 8x8 (got {size[0]}x{size[1]})")
    _check(0 < cfg.fov < 170, f"--fov must be in (0, 170) degrees (got {cfg.fov:g})")
    _check(cfg.orbit_radius > 0, f"--orbit-radius must be > 0 (got {cfg.orbit_radius:g})")
    _check(cfg.orbit_height - cfg.height_wobble > 0.05, "--orbit-height minus --height-wobble must stay above the ground")
    _check(0 < cfg.arc, f"--arc must be > 0 degrees (got {cfg.arc:g})")
    _check(cfg.ground_half > 0, f"--ground-half must be > 0 (got {cfg.ground_half:g})")
    _check(np.linalg.norm(cfg.sun_dir) > 0, "--sun-dir must not be zero")
    for name in ("sun_color", "ambient", "sky"):
        _nonneg(name.replace("_", "-"), getattr(cfg, name))
    if medium.get("density") is not None:
        _nonneg("density", medium["density"])
    if medium.get("height_scale") is not None:
        _check(medium["height_scale"] > 0, f"--height-scale must be > 0 (got {medium['height_scale']:g})")
    if "airlight" in medium:
        _nonneg("airlight", medium["airlight"])
    if "march_steps" in medium:
        _check(medium["march_steps"] >= 1, f"--march-steps must be at least 1 (got {medium['march_steps']})")
    if "far" in medium:
        _check(medium["far"] > 0, f"--far must be > 0 (got {medium['far']:g})")
    for key in ("beta_d", "beta_b", "veil"):
        if key in medium:
            _nonneg(key.replace("_", "-"), medium[key])
    if "albedo" in medium:
        _check(all(0 <= a <= 1 for a in medium["albedo"]), f"--albedo must be in [0, 1] (got {_fmt(medium['albedo'])})")
    if "sun_scatter" in medium:
        _nonneg("sun-scatter", medium["sun_scatter"])
    if "hg_g" in medium:
        _check(-1 < medium["hg_g"] < 1, f"--hg-g must be in (-1, 1) (got {medium['hg_g']:g})")
    if "phase" in medium:
        _check(medium["phase"] in PHASES, f"unknown --phase '{medium['phase']}' (choose hg or sggx)")
        from .synth.media import sggx_matrix

        _check(len(medium["sggx"]) == 6, "--sggx takes six numbers: S11,S22,S33,S12,S13,S23")
        eig = np.linalg.eigvalsh(sggx_matrix(medium["sggx"]))
        _check(bool(eig.min() > 0), f"--sggx must be symmetric positive definite (got {_fmt(medium['sggx'])})")
    _check(cfg.gt in GT_MODES, f"unknown --gt '{cfg.gt}' (choose all or test)")
    _check(cfg.num_points >= 0, f"--num-points must be ≥ 0 (got {cfg.num_points})")
    _nonneg("noise-std", cfg.noise_std)
    _nonneg("exposure-jitter", cfg.exposure_jitter)
    _check(cfg.chunk >= 1, f"--chunk must be at least 1 (got {cfg.chunk})")
    _check(cfg.spp >= 1, f"--spp must be at least 1 (got {cfg.spp})")
    _check(cfg.max_depth >= 1, f"--max-depth must be at least 1 (got {cfg.max_depth})")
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

    width, height = cfg.image_size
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
    record["size"] = list(cfg.image_size) if cfg.over is None else None
    if not cfg.exposure_jitter:
        record.pop("exposure_jitter")  # scenes without it keep the metadata they had before it existed
    if cfg.encoding is None:
        record.pop("encoding")  # likewise: the resolved encoding is recorded at the top of metadata.json
    # the ray caster's scenes keep the metadata they had before the other sources existed
    extra = {"raycast": (), "mitsuba": ("renderer", "albedo", "spp", "max_depth")}[cfg.renderer]
    if cfg.over is not None:
        extra = ("over", "run", "transmission")
        record["over"] = str(cfg.over)
    for key in ("renderer", "albedo", "spp", "max_depth", "over", "run", "transmission"):
        if key not in extra:
            record.pop(key)
    record.update({k: medium.get(k) for k in MEDIUM_KEYS})  # resolved values; None: not used by this preset
    if "albedo" in extra:
        record["albedo"] = medium.get("albedo")
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in record.items()}


def _raycast_source(cfg: SynthConfig, medium_params: dict[str, object]):
    from .synth.colmap_text import track_points
    from .synth.render import SceneSource, render_view
    from .synth.scene import default_scene

    scene = default_scene(cfg.ground_half)
    cameras = build_cameras(cfg)
    lighting = build_lighting(cfg)
    medium = build_medium(cfg.preset, medium_params)
    record = {"preset": cfg.preset, "airlight": list(medium.airlight),
              **{k: (list(v) if isinstance(v, tuple) else v) for k, v in medium_params.items() if k != "airlight"}}
    record["transmission"] = {
        "clear": "1 everywhere",
        "fog": "exp(-integral of sigma0*exp(-z/H) along the ray to the surface, or to `far` for background rays)",
        "underwater": "exp(-beta_d * range); 0 for background rays",
    }[cfg.preset]
    return SceneSource(
        label=f"synth {cfg.preset}", cameras=cameras,
        render=lambda i: render_view(scene, lighting, cameras[i], medium, chunk=cfg.chunk),
        points=lambda depths, cleans: track_points(scene, cameras, depths, cleans, np.random.default_rng(cfg.seed),
                                                   cfg.num_points),
        medium_record=record, scene_center=list(scene.center), scene_radius=scene.radius, scene=scene.describe())


def _mitsuba_source(cfg: SynthConfig, medium_params: dict[str, object]):
    from .synth.physical import PhysicalLighting, mitsuba_source

    sun = np.asarray(cfg.sun_dir, float)
    lighting = PhysicalLighting(tuple(float(x) for x in sun / np.linalg.norm(sun)), cfg.sun_color, cfg.sky)
    return mitsuba_source(cfg.preset, medium_params, build_cameras(cfg), lighting, cfg.ground_half, spp=cfg.spp,
                          max_depth=cfg.max_depth, seed=cfg.seed, num_points=cfg.num_points)


def _over_source(cfg: SynthConfig, medium_params: dict[str, object]):
    """The capture's photos under a laid medium (`synth/over.py`), with the depth the run renders."""
    import torch

    from .model.frames import render_frame
    from .scene.views import camera_from_view
    from .synth.over import over_source
    from .train.config import sh_degree_at
    from .train.runs import find_run, load_run

    work = Path(cfg.over)
    run_dir = find_run(work, cfg.run)
    model, dataset, tcfg, step = load_run(run_dir, "cpu", load_images=True)
    degree = sh_degree_at(step, tcfg.sh_degree_interval, tcfg.max_sh_degree)
    chosen = list(range(len(dataset.views)))
    if 0 < cfg.views < len(chosen):
        chosen = sorted(set(np.linspace(0, len(chosen) - 1, cfg.views).round().astype(int).tolist()))
    depths = []
    with torch.no_grad(), progress() as bar:
        task = bar.add_task(f"synth --over: depth of {run_dir.name}", total=len(chosen))
        for i in chosen:
            frame = render_frame(model, camera_from_view(dataset.views[i], "cpu"), degree, "auto")
            # the medium ends where the run sees nothing (over_source puts a far bound there)
            depths.append(np.where((frame["depth"] > 0) & (frame["alpha"] > 0.5), frame["depth"], np.inf))
            bar.advance(task)
    if not any(np.isfinite(d).any() for d in depths):
        raise UserError("the run renders no depth for these views (an empty model?)", run_dir)
    sun = np.asarray(cfg.sun_dir, float)
    return over_source(dataset, chosen, depths, cfg.preset, medium_params,
                       transmission=cfg.transmission or (OVER_TRANSMISSION if medium_params.get("density") is None
                                                         and cfg.preset == "fog" else None),
                       sun_dir=tuple(float(x) for x in sun / np.linalg.norm(sun)), sun_color=cfg.sun_color,
                       describe={"capture": str(work), "run": run_dir.name, "run_step": step})


def scene_encoding(cfg: SynthConfig) -> str:
    """The encoding images/ and gt/clean/ are written in: ``--encoding``, else linear, or with --over the
    capture's (SPEC §1a: a camera's photos are sRGB; the laid medium is added in linear light between)."""
    if cfg.encoding is not None:
        if cfg.encoding not in encodings.ENCODINGS:
            raise UserError(f"unknown --encoding {cfg.encoding!r} (choose {', '.join(encodings.ENCODINGS)})")
        return cfg.encoding
    if cfg.over is not None:
        from .scene.dataset import read_encoding

        return read_encoding(Path(cfg.over) / "calibrate")[0]
    return "linear"


def photo_colours(points: list, photos: list[np.ndarray]) -> list:
    """The points with the colour real SfM gives them (COLMAP: the mean over a point's observations of the
    photo's pixel there), the medium and the noise included; the clean colour would hand the truth to any
    model seeded from the points."""
    out = []
    for point in points:
        colours = [photos[v][min(int(y), photos[v].shape[0] - 1), min(int(x), photos[v].shape[1] - 1)]
                   for v, x, y in point.track]
        mean = np.mean(np.asarray(colours, np.float64), axis=0)
        out.append(dataclasses.replace(point, color=tuple(int(c) for c in np.clip(np.round(mean), 0, 255))))
    return out


def run(cfg: SynthConfig) -> Path:
    """Render the scene and write OUT (through a staging folder swapped in at the end). Returns OUT."""
    from .synth.colmap_text import write_model

    medium_params = validate(cfg)
    encoding = scene_encoding(cfg)
    out = Path(cfg.out)
    _check_out(out, cfg.overwrite)
    if cfg.over is not None and not Path(cfg.over).is_dir():
        raise UserError("no workspace here (--over takes the folder calibrate and train wrote)", cfg.over)
    try:
        staging = atomic.new_staging_dir(out)
    except OSError as exc:
        raise UserError(f"cannot write here ({exc.strerror or exc})", out) from None

    try:
        if cfg.over is not None:
            source = _over_source(cfg, medium_params)
        elif cfg.renderer == "mitsuba":
            source = _mitsuba_source(cfg, medium_params)
        else:
            source = _raycast_source(cfg, medium_params)
        cameras = source.cameras
        test_views = test_view_indices(len(cameras))
        gt_views = set(range(len(cameras))) if cfg.gt == "all" else set(test_views)
        noise_rng = np.random.default_rng(cfg.noise_seed)
        exposure_rng = np.random.default_rng([cfg.noise_seed, 1])
        gains: dict[str, list[float]] = {}
        depths, cleans, photos = [], [], []
        veil_num, veil_den = np.zeros(3), np.zeros(3)
        with progress() as bar:
            task = bar.add_task(source.label, total=len(cameras))
            for i, cam in enumerate(cameras):
                view = source.render(i)
                observed = view.observed
                if source.veil_airlight:  # S = A (1 − t) by least squares over every pixel
                    veil = 1.0 - view.transmittance.astype(np.float64)
                    veil_num += (view.inscatter * veil).reshape(-1, 3).sum(0)
                    veil_den += (veil * veil).reshape(-1, 3).sum(0)
                if cfg.exposure_jitter > 0:
                    gain = np.exp(exposure_rng.normal(0.0, cfg.exposure_jitter, 3)).astype(np.float32)
                    gains[cam.name] = [float(g) for g in gain]
                    observed = observed * gain
                if cfg.noise_std > 0:
                    observed = observed + noise_rng.normal(0.0, cfg.noise_std, observed.shape).astype(np.float32)
                stem = Path(cam.name).stem
                # rendered (or laid on) in linear light; written as a camera of this encoding would
                photos.append(_to_u8(encodings.encode(observed, encoding)))
                _write_png(staging / "images" / cam.name, photos[-1])
                _write_png(staging / "gt" / "clean" / cam.name, _to_u8(encodings.encode(view.clean, encoding)))
                if i in gt_views:
                    _write_npy(staging / "gt" / "depth" / f"{stem}.npy", view.depth.astype(np.float32))
                    _write_npy(staging / "gt" / "transmission" / f"{stem}.npy", view.transmittance.astype(np.float32))
                    if cfg.inscatter:
                        _write_npy(staging / "gt" / "inscatter" / f"{stem}.npy", view.inscatter.astype(np.float32))
                depths.append(view.depth)
                cleans.append(view.clean)
                bar.advance(task)
        points = photo_colours(source.points(depths, cleans), photos)
        write_model(staging / "sparse" / "0", cameras, points)

        medium_record = dict(source.medium_record)
        if source.veil_airlight:
            medium_record["airlight"] = [float(x) for x in veil_num / np.maximum(veil_den, 1e-12)]
            medium_record["airlight_definition"] = ("the veil the photos show: the least-squares A of S = A (1 - t) "
                                                    "over every pixel of every view (S = I - J t)")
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
            "encoding": encoding,
            "versions": _versions(),
            "config": config_record(cfg, medium_params),
            "seeds": {"seed": cfg.seed, "noise_seed": cfg.noise_seed},
            "scene_center": source.scene_center,
            "scene_radius": source.scene_radius,
            "camera_spread": spread,
            "conventions": {
                "world": source.world,
                "poses": "COLMAP world-to-camera, OpenCV axes (x right, y down, z forward)",
                "pixels": "pixel (col, row) centre at (col + 0.5, row + 0.5)",
                "depth": "camera-space z, inf where the ray hits nothing",
                "images": {"linear": "linear radiance in [0, 1] quantised to 8 bits, no gamma",
                           "srgb": "linear radiance in [0, 1] encoded with the sRGB curve, quantised to 8 bits "
                                   "(as a camera writes a photo); gt/clean likewise"}[encoding],
            },
            "images": names,
            "test_images": [names[i] for i in test_views],
            "gt_depth_transmission_images": [names[i] for i in sorted(gt_views)],
            "num_points": len(points),
            "mean_track_length": (sum(len(p.track) for p in points) / len(points)) if points else 0.0,
            "scene": source.scene,
        })
        atomic.replace_dir(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    info(f"[green]synth[/green]: {len(cameras)} views, {len(points)} tracked points → {out}")
    return out
