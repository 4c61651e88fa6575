"""`--model hybrid` ("ScatterSplatting", SPEC §4): 3D Gaussians for surfaces plus the volumetric medium.

Per view (SPEC §1), with τ_i, S_i = (1 − τ_B,i) A_i from `medium_view` and c_i the Gaussians' SH colour:

    c'_i = τ_i c_i + S_i,   C = Σ T_i α_i c'_i + T_N A_∞
    Î_surf = Σ T_i α_i τ_i c_i,   Î_vol = Σ T_i α_i S_i + T_N A_∞,   Ĵ = Σ T_i α_i c_i + T_N bg

bg is the medium's colour of what lies beyond the far bound (the sky): the clean image of a ray that
hits nothing is that radiance seen without the medium, as `synth` writes gt/clean (its ``sky``). In
water the far colour is unobservable (τ_B(far) ≈ 0) and stays where it started, at the veiling light.
(Black where the medium hides the far colour, τ(far) < 1-5 %, was measured on issue 21's sweep and
dropped: −2.4 dB on the surfaces of a homogeneous fog and −0.2 to −2.3 dB under water, where the
Gaussians' coverage of the surfaces is not quite 1 and the far colour fills the rest.)

One rasterizer call composites the per-Gaussian channels: in training [c'_i, mean τ_i] (4 channels,
the loss needs only C), with ``components=True`` [τ_i c_i, S_i, c_i, τ_i] (12 channels). A_∞ is added
with the residual transmittance T_N = 1 − alpha afterwards, since it varies per pixel.

Regulariser (recorded in the manifest with its weight): squared-difference total variation of the raw
medium grid (Plenoxels), which keeps the medium low-frequency — it cannot take over surface texture —
and fills cells no view constrains from their neighbours. The frustum lattice is itself coarse (one
ray per ~16 pixels), so the medium image cannot carry the scene's detail either way.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..common.console import info
from ..common.media import MEDIA
from ..io.ply import GaussianPly
from ..losses.medium import total_variation
from ..raster import Camera, rasterize
from . import gaussians as G
from .base import ModelSpec, Render, option
from .gaussians import scene_extent
from .medium import HG_G_MAX, LIGHT_TRANSMITTANCES, PHASES, MediumField, MediumInit
from .medium_init import dehazed_track_colours, initial_medium, up_direction
from .medium_native import KERNELS
from .medium_native import total_variation as native_total_variation
from .medium_view import EVALUATIONS
from .splat import GaussianSplatModel, SplatOptions, start_gains


FAR_MARGIN = 1.5  # the far bound is at least this many times the farthest seed point's distance
CLEAN_FAR = ("sky", "photo")
SEED_COLOURS = ("photo", "dehazed")
VEIL_RATIOS = ("off", "learn")


@dataclass(frozen=True)
class HybridOptions(SplatOptions):
    """Options of the medium branch, and the appearance every Gaussian model has (all recorded in the train
    manifest)."""

    kind: str = option("fog", "--medium", "Medium: fog (SPEC §1-2) or water (SeaThru: separate direct and "
                       "back-scatter extinction).", choices=MEDIA)
    # grid nodes per axis over the contracted space [-2, 2]³ (half inside the box)
    resolution: int = option(32, "--medium-grid", "Medium grid nodes per axis.")
    samples: int = option(32, "--medium-samples", "Quadrature intervals per ray.")
    evaluation: str = option("frustum", "--medium-eval", "Medium per view on a coarse frustum lattice, or K "
                             "samples to every Gaussian.", choices=tuple(EVALUATIONS))
    cell_px: float = 16.0  # frustum lattice spacing in pixels
    max_rays: int = 32  # at most this many lattice rays per image axis
    far_factor: float = option(10.0, "--medium-far", "Far bound of the medium, in scene extents (rays that hit "
                               "nothing end there).")
    # Adam on the raw grid and the lights (SPEC §5). Measured on sample_data/fog: 10× this (5e-3) lets the
    # Gaussians take the fog back and the medium fade (airlight 0.63 against 0.72-0.80, no clean gain).
    lr: float = option(5e-4, "--medium-lr", "Medium learning rate, decayed 10× over the run.")
    lr_final: float = 5e-5  # the rate decays exponentially to this over the run (--medium-lr sets lr / 10)
    scale_lr: float = 1e-2  # the global extinction log-scale (the level of the whole medium) ...
    scale_lr_final: float = 1e-3  # ... decayed to this
    # the global lights and the far colour: a handful of numbers, not a field, so a fast rate cannot carry
    # scene detail. Issue 21's sweep (docs/results.md): at the grid's 5e-4 the light fog's airlight stays
    # where haze-lines put it (0.36 against 0.72-0.80), the Gaussians take the haze and the photos' fit
    # falls 5 dB below 3dgs; at 1e-2 the worst fog scene goes from -4.3 to +3.9 dB on the surfaces
    lights_lr: float = option(1e-2, "--medium-lights-lr", "Learning rate of the medium's global lights (ambient "
                              "and sun), decayed 10× over the run.")
    lights_lr_final: float = 1e-3  # ... decayed to this (--medium-lights-lr sets lights_lr / 10)
    far_lr: float = option(1e-2, "--medium-far-lr", "Learning rate of the colour beyond the far bound (the sky), "
                           "decayed 10× over the run.")
    far_lr_final: float = 1e-3  # ... decayed to this (--medium-far-lr sets far_lr / 10)
    height_trend: bool = option(False, "--medium-height-trend", "Learn a global exponential trend of the extinction "
                                "with height (off by default: on issue 21's sweep it cost up to 4.7 dB).",
                                sets=True)
    far_hold: int = option(0, "--medium-far-hold", "Steps at the start during which the far colour learns at a "
                           "twentieth of its rate, so that the sky's light informs the medium first.")
    seed_colours: str = option("dehazed", "--seed-colours", "The seed Gaussians' colours: dehazed by the starting "
                               "medium from every observation of the point, or the SfM points' own (photo: what "
                               "the photos show, haze included, which the Gaussians then keep).",
                               choices=SEED_COLOURS)
    clean_far: str = option("photo", "--clean-far", "What the clean render shows where a ray passes every "
                            "Gaussian: the far radiance the photo shows there (photo: A_inf, the sky only as "
                            "far as the medium lets it be seen), or the learned far colour (sky), which no "
                            "photo pins down where the medium hides it.", choices=CLEAN_FAR)
    colour_hold: int = option(0, "--colour-hold", "Steps at the start during which the Gaussians' colours learn "
                              "at a tenth of their rate, so that the medium takes the haze first.")
    tv_weight: float = option(1e-3, "--medium-tv", "Weight of the medium's total-variation prior.")
    init: str = option("tracks", "--medium-init", "Start the airlight and extinction from the SfM tracks' "
                       "colours over distance, single-image haze-lines, or defaults.",
                       choices=("tracks", "hazelines", "default"))
    init_views: int = 8  # views the haze-lines initialisation looks at
    water_tracks: bool = option(False, "--medium-water-tracks", "Water: start both extinctions and the veil "
                                "from SeaThru's two-extinction form fitted to the SfM tracks, instead of one "
                                "extinction for both.", sets=True)
    kernel: str = option("auto", "--medium-kernel", "The medium's lattice, lookups and prior in native CPU kernels "
                         "(auto: on the CPU) or in plain torch (their twin; CUDA always uses it).",
                         choices=KERNELS)
    precision: str = option("auto", "--medium-precision", "bf16 autocast for the medium branch: on CUDA (auto), "
                            "everywhere (bf16) or never.", choices=("auto", "bf16", "fp32"))
    # SPEC §1-2 revised (issue 41); each default is the model before them, bit for bit
    veil_ratio: str = option("off", "--veil-ratio", "Fog: the veil's own extinction sigma_B = kappa * sigma_D, "
                             "kappa a learned ratio per channel started from the SfM tracks' two-extinction "
                             "fit (learn), or one extinction for both (off).", choices=VEIL_RATIOS)
    phase: str = option("sggx", "--phase", "The medium's phase function: SGGX microflakes, or their mixture "
                        "with a learned Henyey-Greenstein lobe (w, g global), which can scatter forward.",
                        choices=PHASES)
    phase_weight: float = option(0.5, "--phase-weight", "With --phase mixture: the Henyey-Greenstein share w "
                                 "at the start, in (0, 1).")
    phase_g: float = option(0.7, "--phase-g", "With --phase mixture: the Henyey-Greenstein asymmetry g at the "
                            "start, in (-0.95, 0.95).")
    light_transmittance: str = option("off", "--light-transmittance", "The sun's light through the medium "
                                      "toward it: not attenuated (off), or the closed form of the height trend's "
                                      "exponential fog over at most the scene box's diagonal (height).",
                                      choices=LIGHT_TRANSMITTANCES)

    def check(self) -> None:
        super().check()
        if self.kind not in MEDIA:
            raise ValueError(f"--medium must be one of {', '.join(MEDIA)}, got {self.kind!r}")
        if self.evaluation not in EVALUATIONS:
            raise ValueError(f"--medium-eval must be one of {', '.join(EVALUATIONS)}, got {self.evaluation!r}")
        if self.kernel not in KERNELS:
            raise ValueError(f"--medium-kernel must be one of {', '.join(KERNELS)}, got {self.kernel!r}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"--medium-precision must be auto, bf16 or fp32, got {self.precision!r}")
        if self.seed_colours not in SEED_COLOURS:
            raise ValueError(f"--seed-colours must be one of {', '.join(SEED_COLOURS)}, got {self.seed_colours!r}")
        if self.clean_far not in CLEAN_FAR:
            raise ValueError(f"--clean-far must be one of {', '.join(CLEAN_FAR)}, got {self.clean_far!r}")
        if self.init not in ("tracks", "hazelines", "default"):
            raise ValueError(f"--medium-init must be tracks, hazelines or default, got {self.init!r}")
        for name in ("resolution", "samples", "max_rays", "init_views"):
            if getattr(self, name) < 2:
                raise ValueError(f"medium {name} must be at least 2, got {getattr(self, name)}")
        for name in ("cell_px", "far_factor", "lr", "lr_final", "scale_lr", "scale_lr_final", "lights_lr",
                     "lights_lr_final", "far_lr", "far_lr_final"):
            if not getattr(self, name) > 0:
                raise ValueError(f"medium {name} must be positive, got {getattr(self, name)}")
        for name, flag in (("colour_hold", "--colour-hold"), ("far_hold", "--medium-far-hold")):
            if getattr(self, name) < 0:
                raise ValueError(f"{flag} must be ≥ 0, got {getattr(self, name)}")
        if self.tv_weight < 0:
            raise ValueError(f"medium tv_weight must be ≥ 0, got {self.tv_weight}")
        if self.veil_ratio not in VEIL_RATIOS:
            raise ValueError(f"--veil-ratio must be one of {', '.join(VEIL_RATIOS)}, got {self.veil_ratio!r}")
        if self.veil_ratio == "learn" and self.kind != "fog":
            raise ValueError("--veil-ratio learn is for --medium fog (water learns its back-scatter as a field)")
        if self.phase not in PHASES:
            raise ValueError(f"--phase must be one of {', '.join(PHASES)}, got {self.phase!r}")
        if not 0 < self.phase_weight < 1:
            raise ValueError(f"--phase-weight must be in (0, 1), got {self.phase_weight}")
        if not abs(self.phase_g) < HG_G_MAX:
            raise ValueError(f"--phase-g must be in (-{HG_G_MAX}, {HG_G_MAX}), got {self.phase_g}")
        if self.light_transmittance not in LIGHT_TRANSMITTANCES:
            raise ValueError(f"--light-transmittance must be one of {', '.join(LIGHT_TRANSMITTANCES)}, got "
                             f"{self.light_transmittance!r}")

    def updated(self, values):
        values = dict(values)
        for rate in ("lr", "lights_lr", "far_lr"):  # --medium-lr, --medium-*-lr: the decay stays 10× over the run
            if rate in values and f"{rate}_final" not in values:
                values[f"{rate}_final"] = values[rate] / 10
        return replace(self, **values)

    def for_checkpoint(self) -> "HybridOptions":
        # the checkpoint replaces the starting medium and the seed: no haze-lines pass, no dehazing of the seed
        return replace(super().for_checkpoint(), init="default", seed_colours="photo")


class HybridModel(GaussianSplatModel):
    name = "hybrid"

    def __init__(self, params: dict[str, Tensor], extent: float, lrs, medium: MediumField, config: HybridOptions,
                 init: MediumInit, reach: float = 0.0):
        super().__init__(params, extent, lrs, background=(0.0, 0.0, 0.0), learn_background=False, options=config)
        self.medium = medium
        self.config = config
        self.init = init
        # the medium ends beyond every surface the seed saw (``reach``: the farthest seed point from any
        # camera), so that no surface lies behind the far bound and every camera ray crosses all of it
        self.far = max(config.far_factor * extent, FAR_MARGIN * reach)

    def to(self, device: torch.device | str) -> "HybridModel":
        super().to(device)
        self.medium.to(device)
        return self

    def view_medium(self, camera: Camera):
        """The medium of one view (frustum lattice or exact per-Gaussian quadrature)."""
        cfg = self.config
        if cfg.evaluation == "frustum":
            return EVALUATIONS["frustum"](self.medium, camera, self.far, cfg.samples, cell_px=cfg.cell_px,
                                          max_rays=cfg.max_rays)
        return EVALUATIONS["gaussian"](self.medium, camera, self.far, cfg.samples)

    def render(self, camera: Camera, *, sh_degree: int, backend: str = "auto", components: bool = False) -> Render:
        return self._render(camera, sh_degree, backend, "components" if components else "train")

    def medium_autocast(self) -> torch.autocast:
        """bf16 autocast around the medium branch: on CUDA by default (``precision`` "auto"), anywhere with
        "bf16". It changes the matrix products (ray directions, projections, the far-field upsampling);
        the transmittance sums stay float32, as autocast keeps cumsum and exp in full precision."""
        device = self.medium.params["grid"].device
        precision = self.config.precision
        enabled = precision == "bf16" or (precision == "auto" and device.type == "cuda")
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)

    def _render(self, camera: Camera, sh_degree: int, backend: str, layout: str) -> Render:
        """``layout``: "train" composites [c', τ̄]; "terms" adds [τc, c] for the consistency terms (the first
        four channels, and so C, are the same numbers as "train"); "components" [τc, S, c, τ]."""
        params, colors = self.splats(camera, sh_degree)
        with self.medium_autocast():
            view = self.view_medium(camera)
            med = view.lookup(params.means)
            far_radiance, far_trans = view.background()
        trans = med.trans_direct.to(colors.dtype)
        scatter = med.scatter.to(colors.dtype)
        far_radiance, far_trans = far_radiance.to(colors.dtype), far_trans.to(colors.dtype)
        if layout == "components":
            channels = torch.cat([trans * colors, scatter, colors, trans], dim=-1)
        else:
            parts = [trans * colors + scatter, trans.mean(-1, keepdim=True)]
            if layout == "terms":
                parts += [trans * colors, colors]
            channels = torch.cat(parts, dim=-1)
        out = rasterize(params, camera, channels, backend=backend)
        residual = 1 - out.alpha  # T_N
        # the clean image of what no Gaussian covers: the far colour, or what the photo shows there (A_∞, which
        # holds the far colour only as far as the medium lets it be seen). Under partial coverage the photo
        # fixes α·(c − A) (fog), so A_∞ ≈ A there makes the clean colour right whatever α is
        sky = far_radiance if self.config.clean_far == "photo" else self.medium.background.to(colors.dtype)
        if layout == "components":
            surface, inscatter, clean, trans_map = out.colors.split(3, dim=-1)
            medium = inscatter + residual * far_radiance
            return Render(rgb=surface + medium, alpha=out.alpha, depth=out.depth, means2d=out.means2d,
                          radii=out.radii, clean=clean + residual * sky, surface=surface, medium=medium,
                          transmission=trans_map + residual * far_trans, medium_view=view)
        rgb = out.colors[..., :3] + residual * far_radiance
        transmission = out.colors[..., 3:4] + residual * far_trans.mean(-1, keepdim=True)
        render = Render(rgb=rgb, alpha=out.alpha, depth=out.depth, means2d=out.means2d, radii=out.radii,
                        transmission=transmission, medium_view=view)
        if layout == "terms":
            surface = out.colors[..., 4:7]
            render = replace(render, surface=surface, medium=rgb - surface,
                             clean=out.colors[..., 7:10] + residual * sky)
        return render

    def regularizers(self, render: Render, view: int) -> dict[str, tuple[float, Tensor]]:
        terms = super().regularizers(render, view)  # the appearance's pull, with --appearance affine
        if self.config.tv_weight:
            tv = native_total_variation if self.medium.native() else total_variation
            terms["medium_tv"] = (self.config.tv_weight, tv(self.medium.params["grid"]))
        return terms

    def param_groups(self) -> list[dict[str, Any]]:
        groups = super().param_groups()
        cfg = self.config
        if cfg.colour_hold:
            for group in groups:
                if group["name"] in ("sh_dc", "sh_rest"):
                    group.update(hold_steps=cfg.colour_hold, hold_scale=0.1)
        p = self.medium.params
        groups.append({"name": "medium_grid", "params": [p["grid"]], "lr": cfg.lr, "lr_final": cfg.lr_final})
        # the global log-scales' rate: the height rate (with --medium-height-trend) and fog's log κ
        scale = ([p["log_sigma_scale"]] + ([p["height_rate"]] if cfg.height_trend else [])
                 + ([p["log_veil_ratio"]] if "log_veil_ratio" in p else []))
        groups.append({"name": "medium_scale", "params": scale, "lr": cfg.scale_lr,
                       "lr_final": cfg.scale_lr_final})
        # the lights' rate: the phase mixture's two numbers shape the sun's term as its direction does
        phase = [p[name] for name in ("phase_weight_logit", "phase_g_raw") if name in p]
        groups.append({"name": "medium_lights", "params": [p["log_ambient"], p["log_sun"], p["sun_dir"], *phase],
                       "lr": cfg.lights_lr, "lr_final": cfg.lights_lr_final})
        # the far colour is seen only by rays that hit nothing: it cannot take haze off the surfaces
        groups.append({"name": "medium_far", "params": [p["background_logit"]], "lr": cfg.far_lr,
                       "lr_final": cfg.far_lr_final, "hold_steps": cfg.far_hold, "hold_scale": 0.05})
        return groups

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "medium": self.medium.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.medium.load_state_dict(state["medium"])

    @torch.no_grad()
    def log_values(self) -> dict[str, Any]:
        m = self.medium
        values = {"airlight": [round(float(a), 5) for a in m.airlight()]}
        if m.veil:
            values["veil_ratio"] = [round(float(k), 5) for k in m.veil_ratio]
        if m.phase == "mixture":
            values["phase_weight"], values["phase_g"] = round(float(m.phase_weight), 5), round(float(m.phase_g), 5)
        return values

    @torch.no_grad()
    def artifacts(self) -> dict[str, dict[str, Any]]:
        m = self.medium
        sigma_d, sigma_b = m.mean_sigma()

        def vec(t: Tensor) -> list[float]:
            return [float(x) for x in t.detach().cpu()]

        info = {
            "medium": m.kind,
            "airlight": vec(m.airlight()),
            "airlight_definition": "L_amb * (sum of sigma_B * albedo) / (sum of sigma_B) over the grid nodes inside "
                                   "the scene box (rho * L_amb for a homogeneous medium; the veiling light for water)",
            "ambient": vec(m.ambient), "sun_radiance": vec(m.sun_radiance), "sun_direction": vec(m.sun_direction),
            "background": vec(m.background),
            "mean_sigma_direct": vec(sigma_d), "mean_sigma_back": vec(sigma_b),
            "scene_box": {"center": vec(m.box_center), "half_size": vec(m.box_half),
                          "contraction": "inf-norm, outside the box maps to [-2, 2]^3"},
            "height_rate": float(m.params["height_rate"]) * m.sigma_unit,
            "height_rate_definition": "k in sigma * exp(-k h), h the height above the scene box centre along up, "
                                      "per world unit (the scale height is 1 / k)",
            "up": vec(m.up),
            "veil_ratio": vec(m.veil_ratio) if m.veil else None,
            "veil_ratio_definition": "kappa in sigma_B = kappa * sigma_D per channel (fog with --veil-ratio learn; "
                                     "null: one extinction for the direct signal and the veil)",
            "phase": {"kind": m.phase,
                      "weight": float(m.phase_weight) if m.phase == "mixture" else 0.0,
                      "g": float(m.phase_g) if m.phase == "mixture" else None,
                      "definition": "f_p = (1 - weight) f_SGGX + weight f_HG(g), cos theta = -omega_light . "
                                    "omega_camera (g > 0: bright looking toward the sun)"},
            "light_transmittance": m.light,
            "far": self.far, "grid_resolution": m.resolution,
            "init": {"airlight": list(self.init.airlight), "sigma": list(self.init.sigma),
                     "sigma_back": list(self.init.sigma_back) if self.init.sigma_back else None,
                     "veil_ratio": list(self.init.veil_ratio) if m.veil else None,
                     "source": self.config.init},
            "units": "radiance in the units of the input images ([0, 1]); extinction per world unit",
        }
        return {**super().artifacts(), "medium.json": info}

    @torch.no_grad()
    def medium_grid(self, resolution: int) -> dict[str, np.ndarray]:
        """The field at ``resolution``³ nodes spanning the scene box (corners included), axes x, y, z in that
        order ([X, Y, Z, 3] arrays), and the global lights. ``sigma_t`` is the extinction of the direct
        signal (fog: σ_t; water: σ_D), ``sigma_back`` water's back-scatter extinction σ_B (and fog's κ σ_D
        with the veil ratio)."""
        if resolution < 2:
            raise ValueError(f"medium grid resolution must be at least 2, got {resolution}")
        m = self.medium
        lo, hi = m.box_center - m.box_half, m.box_center + m.box_half
        axes = [torch.linspace(float(lo[i]), float(hi[i]), resolution, device=lo.device) for i in range(3)]
        points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        parts = [m.query(chunk) for chunk in points.split(1 << 16)]
        shape = (resolution,) * 3 + (3,)

        def grid(name: str) -> np.ndarray:
            return torch.cat([getattr(p, name) for p in parts]).reshape(shape).float().cpu().numpy()

        def vec(t: Tensor) -> np.ndarray:
            return t.detach().float().cpu().numpy()

        out = {"kind": np.array(m.kind), "box_min": vec(lo), "box_max": vec(hi),
               "axis_x": vec(axes[0]), "axis_y": vec(axes[1]), "axis_z": vec(axes[2]),
               "sigma_t": grid("sigma_direct"), "albedo": grid("albedo"),
               "ambient": vec(m.ambient), "sun_radiance": vec(m.sun_radiance),
               "sun_direction": vec(m.sun_direction), "background": vec(m.background),
               "airlight": vec(m.airlight())}
        if m.kind == "water" or m.veil:
            out["sigma_back"] = grid("sigma_back")
        return out


def scene_box(dataset, points: np.ndarray, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box around the camera centres and the bulk (2-98 %) of the seed points, padded."""
    centers = np.array([v.center for v in dataset.views], np.float64)
    pts = np.asarray(points, np.float64)
    parts = [centers]
    if len(pts):
        parts.append(np.percentile(pts, [2, 98], axis=0))
    allp = np.concatenate(parts)
    lo, hi = allp.min(0), allp.max(0)
    center = (lo + hi) / 2
    half = (hi - lo) / 2 * (1 + pad)
    half = np.maximum(half, 1e-3 * max(float(half.max()), 1e-6) + 1e-6)
    return center, half


def farthest_point(dataset, points: np.ndarray) -> float:
    """The largest distance from any camera centre to any of ``points`` (0 without points)."""
    pts = np.asarray(points, np.float64)
    if not len(pts):
        return 0.0
    centers = np.array([v.center for v in dataset.views], np.float64)
    return float(max(np.linalg.norm(pts - c, axis=1).max() for c in centers))


def _dehaze_seed(params: dict[str, Tensor], dataset, start: MediumInit, extent: float,
                 gains: dict[int, np.ndarray] | None = None) -> None:
    """The seed Gaussians that sit on an SfM point take that point's colour dehazed by the starting medium
    (`medium_init.dehazed_track_colours`); the others keep theirs."""
    from scipy.spatial import cKDTree

    from ..io.ply import rgb_to_sh_dc

    xyz, clean = dehazed_track_colours(dataset, start, gains)
    if not len(xyz):
        return
    means = params["means"].detach().cpu().double().numpy()
    gap, nearest = cKDTree(xyz).query(means)
    on_point = gap <= 1e-6 * max(extent, 1e-12)
    sh = params["sh_dc"].detach().clone()
    sh[torch.from_numpy(on_point)] = torch.as_tensor(rgb_to_sh_dc(clean[nearest[on_point]]), dtype=sh.dtype)
    params["sh_dc"] = sh
    info(f"train: {int(on_point.sum())} of {len(means)} seed colours dehazed by the starting medium")


def build_hybrid(init: GaussianPly, dataset, cfg, model_class: type = HybridModel, **extra) -> HybridModel:
    """The hybrid model (or a subclass, given its extra constructor arguments) from the seed Gaussians."""
    mcfg: HybridOptions = cfg.model_options
    params = G.params_from_ply(init, cfg.max_sh_degree)
    extent = scene_extent(dataset)
    center, half = scene_box(dataset, init.means)
    # --appearance affine: each photo's gain comes out of the colours the medium and the seed start from
    gains = start_gains(dataset, dataset.split("train"), mcfg)
    start = initial_medium(dataset, mcfg, gains)
    if mcfg.seed_colours == "dehazed" and dataset.images:
        _dehaze_seed(params, dataset, start, extent, gains)
    start = replace(start, phase_weight=mcfg.phase_weight, phase_g=mcfg.phase_g)
    field = MediumField(mcfg.kind, center, half, mcfg.resolution, sigma_unit=1.0 / extent, init=start,
                        up=up_direction(dataset), kernel=mcfg.kernel, veil_ratio=mcfg.veil_ratio == "learn",
                        phase=mcfg.phase, light=mcfg.light_transmittance)
    model = model_class(params, extent, cfg.learning_rates, field, mcfg, start,
                        reach=farthest_point(dataset, init.means), **extra)
    model.start_gains = gains
    return model


SPEC = ModelSpec(name="hybrid", summary="ScatterSplatting: Gaussians for surfaces plus the volumetric medium",
                 build=build_hybrid, options=HybridOptions, has_medium=True)
