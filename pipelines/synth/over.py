"""A known medium laid on real photos: a benchmark made from a calibrated clear capture.

Each undistorted photo J of the capture, with the z-depth a run trained on it renders (turned into the
distance r along each pixel's ray), becomes the photo of the same scene in a homogeneous medium:

    fog    I = J t + (A + s E f_HG(ω_l → −d)) (1 − t),   t = e^{−σ r}     (s: sun in-scatter weight)
    water  I = J e^{−β_D r} + B∞ (1 − e^{−β_B r})                        (SeaThru, per channel)

The law holds in linear light (SPEC §1a): J is the photo decoded with the capture's encoding (the dataset
decodes it), the medium is laid on there, and `synth` encodes the result back as the camera did.
The clean truth is the photo itself, the poses and points are the capture's, the transmittance t (fog)
or e^{−β_D r} (water) and the in-scatter S = I − J t are exact by construction. Single scattering with a
sun that the medium does not dim: the real photos bring the texture, the lighting and the camera of a
real capture; the medium is the textbook one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class LaidMedium:
    kind: str  # "fog" | "water"
    sigma: Vec3  # fog: σ per channel; water: β_D (per unit of the capture's frame)
    sigma_back: Vec3  # water: β_B; fog: the same as sigma
    airlight: Vec3  # fog: A; water: the veiling light B∞
    sun_scatter: float = 0.0  # fog: weight s of the single-scattered sunlight
    hg_g: float = 0.6
    sun_dir: Vec3 = (0.0, 0.0, 1.0)  # toward the sun, in the capture's world frame
    sun_color: Vec3 = (1.0, 1.0, 1.0)


def ray_ranges(depth: np.ndarray, K: np.ndarray) -> np.ndarray:  # [H, W] z-depth -> [H, W] distance along the ray
    """r = z · |(x, y, 1)|, (x, y) the pixel centre's normalised camera coordinates."""
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (cols - K[0, 2]) / K[0, 0]
    y = (rows - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(1.0 + x * x + y * y)


def extinction_for(ranges: list[np.ndarray], target: float, ratio: Vec3 = (1.0, 1.0, 1.0)) -> float:
    """The scale k of the extinctions k · ratio that gives the median pixel (over every view, the
    transmittance averaged over channels) the transmittance ``target``."""
    r = np.concatenate([np.asarray(x, np.float64).ravel() for x in ranges])
    r = r[np.isfinite(r) & (r > 0)]
    if not len(r):
        raise ValueError("no pixel has a depth")
    rate = np.asarray(ratio, np.float64)
    rate = rate / rate.mean()
    median = float(np.median(r))

    def transmission(k: float) -> float:  # the channel-mean transmittance at the median distance
        return float(np.exp(-k * rate[None, :] * median).mean())

    lo, hi = 0.0, -math.log(target) / median
    while transmission(hi) > target:  # the mean over channels decays slower than its slowest channel
        hi *= 2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if transmission(mid) > target else (lo, mid)
    return 0.5 * (lo + hi) / rate.mean()


def henyey_greenstein(cos_theta: np.ndarray, g: float) -> np.ndarray:
    return (1.0 - g * g) / (4.0 * math.pi * np.power(1.0 + g * g - 2.0 * g * cos_theta, 1.5))


def lay_medium(
    photo: np.ndarray,  # [H, W, 3] clean radiance J in [0, 1]
    ranges: np.ndarray,  # [H, W] distance along each pixel's ray (finite)
    directions: np.ndarray,  # [H, W, 3] unit world directions of the rays (the sun term only)
    medium: LaidMedium,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # (I, t, S), each [H, W, 3] float32
    """The photo seen through ``medium`` (module docstring); t is the direct signal's transmittance."""
    r = np.asarray(ranges, np.float64)[..., None]
    trans = np.exp(-np.asarray(medium.sigma, np.float64) * r)
    trans_back = trans if medium.kind == "fog" else np.exp(-np.asarray(medium.sigma_back, np.float64) * r)
    veil = np.broadcast_to(np.asarray(medium.airlight, np.float64), trans.shape)
    if medium.kind == "fog" and medium.sun_scatter > 0:
        sun = np.asarray(medium.sun_dir, np.float64)
        sun = sun / np.linalg.norm(sun)
        phase = henyey_greenstein(np.asarray(directions, np.float64) @ sun, medium.hg_g)  # [H, W]
        veil = veil + medium.sun_scatter * np.asarray(medium.sun_color, np.float64) * phase[..., None]
    inscatter = veil * (1.0 - trans_back)
    observed = np.asarray(photo, np.float64) * trans + inscatter
    return observed.astype(np.float32), trans.astype(np.float32), inscatter.astype(np.float32)


def _pixel_directions(view, shape: tuple[int, int]) -> np.ndarray:  # -> [H, W, 3] unit world directions
    h, w = shape
    K = np.asarray(view.K)
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], axis=-1)
    world = cam @ np.asarray(view.cam_from_world)[:3, :3]  # Rᵀ applied to every pixel's direction
    return world / np.linalg.norm(world, axis=-1, keepdims=True)


def over_source(dataset, chosen: list[int], depths: list[np.ndarray], preset: str, params: dict, *,
                transmission: float | None, sun_dir: Vec3, sun_color: Vec3, describe: dict):
    """`synth --over`: views ``chosen`` of ``dataset`` (the capture at the run's size) under the medium of
    ``params``, with ``depths`` [H, W] (z, inf where the run sees nothing) rendered by the run; as a
    SceneSource. ``transmission``: the extinction is scaled to give the median pixel this transmittance."""
    from .cameras import Camera
    from .colmap_text import TrackedPoint
    from .render import SceneSource, ViewRender

    views = [dataset.views[i] for i in chosen]
    ranges = [ray_ranges(d, np.asarray(v.K)) for d, v in zip(depths, views)]
    seen = np.concatenate([r[np.isfinite(r)] for r in ranges])
    far = float(np.percentile(seen, 99))  # where the run sees nothing the medium ends here
    ranges = [np.where(np.isfinite(r), r, far) for r in ranges]
    kind = "fog" if preset == "fog" else "water"
    if kind == "fog":
        density = params.get("density")
        if transmission is not None:
            density = extinction_for(ranges, transmission)
        sigma = sigma_back = (float(density),) * 3
        airlight = params["airlight"]
    else:
        sigma, sigma_back = params["beta_d"], params["beta_b"]
        if transmission is not None:  # both extinctions scaled by the one factor that gives the median
            k = extinction_for(ranges, transmission, sigma) / float(np.mean(sigma))
            sigma, sigma_back = tuple(k * b for b in sigma), tuple(k * b for b in sigma_back)
        airlight = params["veil"]
    laid = LaidMedium(kind, tuple(float(x) for x in sigma), tuple(float(x) for x in sigma_back),
                      tuple(float(x) for x in airlight), float(params.get("sun_scatter") or 0.0),
                      float(params.get("hg_g") or 0.6), tuple(sun_dir), tuple(float(x) for x in sun_color))
    cameras = [Camera(Path(v.name).stem + ".png", int(v.width), int(v.height), float(v.K[0, 0]), float(v.K[1, 1]),
                      float(v.K[0, 2]), float(v.K[1, 2]), np.asarray(v.cam_from_world)[:3, :3].copy(),
                      np.asarray(v.cam_from_world)[:3, 3].copy()) for v in views]

    def render(i: int) -> ViewRender:
        photo = np.asarray(dataset.images[chosen[i]], np.float32)
        directions = _pixel_directions(views[i], photo.shape[:2]) if laid.sun_scatter > 0 else None
        observed, trans, inscatter = lay_medium(photo, ranges[i], directions, laid)
        return ViewRender(observed=observed, clean=photo, depth=depths[i].astype(np.float32), transmittance=trans,
                          inscatter=inscatter)

    def points(_depths, _cleans) -> list:
        slot = {v: k for k, v in enumerate(chosen)}
        out = []
        for track in dataset.tracks:
            obs = tuple((slot[int(v)], float(p[0]), float(p[1])) for v, p in zip(track.view_indices, track.pixels)
                        if int(v) in slot)
            if len(obs) >= 2:
                colour = tuple(int(c) for c in np.clip(np.round(np.asarray(track.rgb) * 255), 0, 255))
                out.append(TrackedPoint(np.asarray(track.xyz, np.float64), colour, obs))
        return out

    median_t = float(np.median(np.concatenate([np.exp(-np.asarray(laid.sigma)[None] * r.reshape(-1, 1)).mean(1)
                                               for r in ranges])))
    record = {"preset": preset, "source": "real photos with a laid medium (synth --over)",
              "airlight": list(laid.airlight), "sigma": list(laid.sigma), "sigma_back": list(laid.sigma_back),
              "sun_scatter": laid.sun_scatter, "hg_g": laid.hg_g, "sun_dir": list(laid.sun_dir),
              "sun_color": list(laid.sun_color), "far": far, "median_transmission": median_t,
              "model": {"fog": "I = J t + (A + sun_scatter * sun_color * HG(sun_dir . d)) (1 - t), t = exp(-sigma r)",
                        "water": "I = J exp(-sigma r) + airlight (1 - exp(-sigma_back r))"}[kind],
              "transmission": "exp(-sigma * r), r the distance along the ray to the run's depth (to `far` where "
                              "it renders none)"}
    return SceneSource(
        label=f"synth --over {describe.get('capture', '')}", cameras=cameras, render=render, points=points,
        medium_record=record, scene_center=[float(x) for x in dataset.scene_center],
        scene_radius=float(dataset.scene_radius), scene={**describe, "photos": [v.name for v in views]},
        world="the capture's own (COLMAP) frame")
