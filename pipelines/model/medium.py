"""The volumetric medium branch: a low-frequency field of extinction, albedo and SGGX microflakes.

The field (SPEC §2) lives on a coarse trilinear grid of raw values over a scene box, with a contraction
(∞-norm version of mip-NeRF 360's) for everything outside it: box coordinates y = (x − centre) / half,
n = ‖y‖∞, contracted y' = y for n ≤ 1 and (2 − 1/n) · y / n beyond, so all of space maps into [−2, 2]³
and the grid's outer half holds the far field. Raw channels per grid node, decoded at a point x:

    fog:    σ_t(x) = σ_unit · exp(r_0:3 + s_0:3)     one extinction for the direct signal and the back-scatter
            (``veil_ratio``: σ_D = σ_t and the veil's own σ_B = κ ⊙ σ_D, κ = exp(v) one learned ratio per
            channel, SPEC §1 revised; κ = 1 is the one-extinction model, the same numbers bit for bit)
    water:  σ_D(x) = σ_unit · exp(r_0:3 + s_0:3),  σ_B(x) = σ_unit · exp(r_3:6 + s_3:6)   (SeaThru: two)
    both:   ρ(x) = sigmoid(r_a:a+3),  S(x) = R(q) diag(exp(l)) R(q)ᵀ    (SGGX, SPD by construction)

Extinctions are stored as logs (times a per-scene unit σ_unit) rather than through a softplus: with raw
grid values and Adam, a learning rate then means a relative change per step whatever the density, so
the medium neither stalls near zero nor jumps when dense. s is one global log-scale per extinction
channel: it moves the level of the whole medium (its own, faster learning rate: one number per channel
cannot carry scene detail), while the grid, at the slow rate of SPEC §5, shapes it.

A second global number, the height rate k, multiplies every extinction by e^{−k h}, h the height above the
box centre along the cameras' up axis (per scene extent): fog thins with height (an exponential
atmosphere), so rays to the sky cross less of it than rays along the ground, and the grid, whose far
field is coarse and learns slowly, cannot make that difference in time on its own. k starts at 0 (no
trend) and, where the model asks for it (hybrid's ``--medium-height-trend``; off by default, so k stays
exactly 0), learns with the log-scales; water finds its own (usually near 0). k is per scene extent: at
the log-scales' Adam rate (1e-2 decayed to 1e-3) it moves at most ~2 extents⁻¹ in a 500-step run, a
world rate of 2 / extent.

Global lighting: ambient radiance L_amb = exp(a), a directional light of radiance E = exp(e) from the unit
direction ω_l, and the colour of what lies beyond the far bound, bg = sigmoid(b). In-scattered radiance
toward the camera (ω_o = −d):

    L_s(x, ω_o) = ρ(x) · (L_amb + E · τ_l(x) · f_p(ω_l → ω_o | S(x)))
    f_SGGX(ω_i → ω_o) = D(ω_h) / (4 σ(ω_i)),  σ(ω) = sqrt(ωᵀ S ω),  D(m) = 1 / (π sqrt(det S) (mᵀ S⁻¹ m)²)

The phase f_p is f_SGGX (``phase="sggx"``), or the mixture of SPEC §2 revised (``phase="mixture"``)

    f_p = (1 − w) f_SGGX + w f_HG(g),   f_HG = (1 − g²) / (4π (1 + g² − 2 g cos θ)^{3/2}),   cos θ = −ω_i · ω_o

with w = sigmoid(m) and g = 0.95 tanh(γ) two learned global numbers. θ is the scattering angle, between the
light's direction of travel (−ω_i: ω_i points toward the light) and the direction it leaves toward the
camera (ω_o): cos θ = (−ω_i) · ω_o, so g > 0 (forward scattering) is bright where the camera looks toward
the light (ω_o ≈ −ω_i, cos θ ≈ 1). w = 0 is f_SGGX bit for bit.

τ_l is the light's transmittance from x toward it (SPEC §2 revised): 1 (``light="off"``), or with
``light="height"`` the closed form of the height trend: toward a light of up-component μ = ω_l · up, the
extinction along x + s ω_l is σ_D(x) e^{−a s} (a = k μ σ_unit per world unit, the field's local value
held), so over a path of at most L (the scene box's diagonal: the far field is the grid's coarse half)

    τ_l(x) = exp(−σ_D(x) ℓ),   ℓ = ∫_0^L e^{−a s} ds = (1 − e^{−a L}) / a      (ℓ = L at a = 0)

→ σ_D(x) / (k μ) as L grows for an exponential atmosphere (a > 0), σ_D(x) L for a homogeneous one.
ℓ is one global number (it depends on k, ω_l, up and the box only), the kernels take it as a tensor.

Along a ray o + u·d, with K intervals [t_k, t_k+1] and the field taken at each interval's midpoint
(exact for a medium that is constant on each interval):

    τ_D(t_k) = exp(−Σ_{j<k} σ_D,j Δ_j),   τ_B likewise with σ_B
    S(t_k)   = Σ_{j<k} τ_B(t_j) (1 − exp(−σ_B,j Δ_j)) L_s,j          = ∫_0^{t_k} τ_B σ_B L_s du

so a Gaussian at distance s_i gets τ_i = τ_D(s_i) and (1 − τ_B,i) A_i = S(s_i) (SPEC §1), and a ray that
hits nothing gets A_∞ = S(far) + τ_B(far) · bg.

The airlight read off the model, Â (the veiling light B_∞ for water), is the isotropic part of the
in-scattered radiance: Â_c = L_amb,c · Σ_x σ_B,c(x) ρ_c(x) / Σ_x σ_B,c(x) over the grid nodes inside the
scene box — exactly ρ · L_amb for a homogeneous medium, the A of I = J t + A (1 − t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..common.media import MEDIA
from ..common.rotations import rotmat_from_unit
from . import medium_native


def contract(y: Tensor) -> Tensor:  # [P, 3] box coordinates -> [P, 3] in [-2, 2]
    """∞-norm scene contraction: identity inside the unit box, (2 − 1/n) y/n outside (n = ‖y‖∞)."""
    n = y.abs().amax(dim=-1, keepdim=True)
    outside = n > 1
    n_safe = torch.where(outside, n, torch.ones_like(n))
    return torch.where(outside, (2 - 1 / n_safe) * (y / n_safe), y)


def _unit(v: Tensor, eps: float = 1e-12) -> Tensor:
    """v / |v| along the last axis (a plain sum of squares: faster than linalg.norm on small rows)."""
    return v * torch.rsqrt((v * v).sum(-1, keepdim=True).clamp_min(eps * eps))


def trilinear(
    values: Tensor,  # [D0, D1, D2, C] node values, nodes spanning [-1, 1] on each axis (corners aligned)
    coords: Tensor,  # [P, 3] in [-1, 1] along (axis 0, axis 1, axis 2); clamped to the grid
) -> Tensor:  # [P, C]
    """Trilinear interpolation by gathering the 8 corner rows (much faster on the CPU than grid_sample,
    whose backward scatters one point at a time); differentiable in ``values`` and ``coords``."""
    dims = values.shape[:3]
    if min(dims) < 2:
        raise ValueError(f"trilinear needs at least 2 nodes per axis, got {list(dims)}")
    channels = values.shape[3]
    size = torch.tensor(dims, dtype=coords.dtype, device=coords.device)
    pos = ((coords + 1) * 0.5 * (size - 1)).clamp(min=torch.zeros_like(size), max=size - 1)
    base = torch.minimum(pos.detach().floor(), size - 2).long()  # [P, 3]
    frac = pos - base.to(pos.dtype)  # [P, 3] in [0, 1]
    s1, s2 = dims[1] * dims[2], dims[2]
    corners = torch.tensor([[d0, d1, d2] for d0 in (0, 1) for d1 in (0, 1) for d2 in (0, 1)],
                           device=coords.device)  # [8, 3]
    offsets = corners[:, 0] * s1 + corners[:, 1] * s2 + corners[:, 2]  # [8]
    index = (base[:, 0] * s1 + base[:, 1] * s2 + base[:, 2])[:, None] + offsets  # [P, 8]
    c = corners.to(frac.dtype)
    weights = (c * frac[:, None, :] + (1 - c) * (1 - frac[:, None, :])).prod(-1)  # [P, 8]
    # one gather for all eight corners (so one scatter in backward, not eight)
    gathered = values.reshape(-1, channels).index_select(0, index.reshape(-1)).view(-1, 8, channels)
    return (weights[..., None] * gathered).sum(1)


def _rotate_inverse(quats_unit: Tensor, vectors: Tensor) -> Tensor:  # [..., 4], [..., 3] -> Rᵀ v [..., 3]
    """Rotate by the conjugate quaternion: Rᵀ v = v + 2 u × (u × v − w v), q = (w, u); shapes broadcast."""
    w, u = quats_unit[..., :1], quats_unit[..., 1:]
    u, vectors = torch.broadcast_tensors(u, vectors)
    inner = torch.cross(u, vectors, dim=-1) - w * vectors
    return vectors + 2 * torch.cross(u, inner, dim=-1)


def sggx_matrix(log_scales: Tensor, quats: Tensor) -> Tensor:  # [P, 3], [P, 4] -> [P, 3, 3]
    """S = R diag(exp(l)) Rᵀ, symmetric positive definite for any raw values."""
    rot = rotmat_from_unit(_unit(quats))
    return rot @ torch.diag_embed(torch.exp(log_scales)) @ rot.transpose(-1, -2)


def sggx_phase(
    log_scales: Tensor,  # [..., 3]
    quats: Tensor,  # [..., 4]
    omega_in: Tensor,  # [..., 3], unit, toward the light
    omega_out: Tensor,  # [..., 3], unit, toward the camera
) -> Tensor:  # [...] (the broadcast shape)
    """SGGX specular microflake phase function f_p(ω_i → ω_o) = D(ω_h) / (4 σ(ω_i)) (Heitz et al. 2015).

    Evaluated in the frame of S's eigenvectors: with l = Rᵀω and s = exp(log_scales),
    σ(ω) = sqrt(Σ s_k l_k²), mᵀ S⁻¹ m = Σ l_k² / s_k, det S = Π s_k. Isotropic S gives 1 / (4π).
    Where ω_i = −ω_o (ω_h undefined) a fixed direction perpendicular to ω_i stands in for ω_h.
    Leading shapes broadcast, and σ(ω_i) is computed at the shape of (S, ω_i) alone: P microflake
    matrices seen from V cameras under one light, [P, 1, ·] against [P, V, 3], rotate ω_i P times, not P·V.
    """
    q = _unit(quats)
    scales = torch.exp(log_scales)
    raw_half = omega_in + omega_out
    degenerate = (raw_half * raw_half).sum(-1, keepdim=True) < 1e-12
    if bool(degenerate.any()):  # looking straight into the light: any m ⊥ ω_i is a limit; take one
        omega_b = omega_in.expand_as(raw_half)
        x_axis = torch.tensor([1.0, 0.0, 0.0], dtype=omega_b.dtype, device=omega_b.device)
        y_axis = torch.tensor([0.0, 1.0, 0.0], dtype=omega_b.dtype, device=omega_b.device)
        axis = torch.where(omega_b[..., :1].abs() < 0.9, x_axis, y_axis)
        raw_half = torch.where(degenerate, torch.cross(omega_b, axis, dim=-1), raw_half)
    half = _unit(raw_half)
    local_h = _rotate_inverse(q, half)  # Rᵀ m
    local_i = _rotate_inverse(q, omega_in)
    quad = (local_h * local_h / scales).sum(-1)
    proj_area = torch.sqrt((local_i * local_i * scales).sum(-1).clamp_min(1e-20))
    normal_dist = 1.0 / (math.pi * torch.sqrt(scales.prod(-1)) * quad * quad)
    return normal_dist / (4.0 * proj_area)


HG_G_MAX = 0.95  # |g| of the Henyey–Greenstein lobe stays below this (g = 0.95 tanh of its raw)
PHASES = ("sggx", "mixture")
LIGHT_TRANSMITTANCES = ("off", "height")


def hg_phase(g: Tensor, cos_theta: Tensor) -> Tensor:  # [...] broadcast -> [...]
    """Henyey–Greenstein f_HG(θ) = (1 − g²) / (4π (1 + g² − 2 g cos θ)^{3/2}), θ the scattering angle (between
    the light's direction of travel and the direction it leaves in); integrates to 1 over the sphere."""
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_theta) ** 1.5)


def light_path_length(rate: Tensor, length: float) -> Tensor:  # a [1] per world unit, L -> ℓ [1]
    """ℓ = ∫_0^L e^{−a s} ds = L φ(a L), φ(x) = (1 − e^{−x}) / x (φ(0) = 1, a series below |x| < 1e-4)."""
    x = rate * length
    small = x.abs() < 1e-4
    x_safe = torch.where(small, torch.ones_like(x), x)
    phi = torch.where(small, 1 - x / 2 + x * x / 6, -torch.expm1(-x_safe) / x_safe)
    return length * phi


@dataclass(frozen=True)
class MediumPoint:
    """The decoded field at P points."""

    sigma_direct: Tensor  # [P, 3] extinction of the direct signal (σ_t for fog, σ_D for water)
    sigma_back: Tensor  # [P, 3] extinction of the back-scatter (the same tensor for fog)
    albedo: Tensor  # [P, 3] single-scattering albedo ρ in [0, 1]
    sggx_log_scales: Tensor  # [P, 3]
    sggx_quats: Tensor  # [P, 4]


@dataclass(frozen=True)
class RayIntegrals:
    """Medium quantities at the K + 1 nodes of each ray (node 0 is the camera centre)."""

    trans_direct: Tensor  # [R, K+1, 3] τ_D(t_k)
    trans_back: Tensor  # [R, K+1, 3] τ_B(t_k)
    scatter: Tensor  # [R, K+1, 3] S(t_k) = ∫_0^{t_k} τ_B σ_B L_s du


@dataclass(frozen=True)
class MediumInit:
    """Starting values, in image units (from single-image haze-lines or defaults)."""

    airlight: tuple[float, float, float]  # the isotropic in-scatter ρ · L_amb
    sigma: tuple[float, float, float]  # extinction of the direct signal (world units⁻¹)
    sigma_back: tuple[float, float, float] | None = None  # water only; None: the same as sigma
    sun_dir: tuple[float, float, float] = (0.0, 0.0, 1.0)  # toward the light, world frame
    sun_fraction: float = 0.1  # E starts at this fraction of L_amb
    veil_ratio: tuple[float, float, float] = (1.0, 1.0, 1.0)  # fog with ``veil_ratio``: κ = σ_B / σ_D at the start
    phase_weight: float = 0.5  # ``phase="mixture"``: w, the Henyey–Greenstein share, at the start
    phase_g: float = 0.7  # ... and its asymmetry g
    albedo: float = 0.5
    background: tuple[float, float, float] = (0.5, 0.5, 0.5)


HEIGHT_LOG_MAX = 8.0  # |k h| at most this: the height trend scales σ by at most e^8 either way


class MediumField:
    """Raw grid plus global lights; tensors live in ``params`` (a ParameterDict the optimiser sees)."""

    def __init__(self, kind: str, box_center, box_half, resolution: int, sigma_unit: float, init: MediumInit,
                 dtype: torch.dtype = torch.float32, up=(0.0, 0.0, 1.0), kernel: str = "torch",
                 veil_ratio: bool = False, phase: str = "sggx", light: str = "off"):
        if kind not in MEDIA:
            raise ValueError(f"medium must be one of {MEDIA}, got {kind!r}")
        if veil_ratio and kind != "fog":
            raise ValueError("the veil ratio κ is fog's: water learns its back-scatter extinction as a field")
        if phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
        if light not in LIGHT_TRANSMITTANCES:
            raise ValueError(f"light transmittance must be one of {LIGHT_TRANSMITTANCES}, got {light!r}")
        if not 0.0 < init.phase_weight < 1.0 or not abs(init.phase_g) < HG_G_MAX:
            raise ValueError(f"the phase mixture starts with w in (0, 1) and |g| < {HG_G_MAX}, got "
                             f"{init.phase_weight}, {init.phase_g}")
        # the options of SPEC §1-2 revised; each off is today's field, its parameters absent
        self.veil, self.phase, self.light = bool(veil_ratio), phase, light
        if resolution < 2:
            raise ValueError(f"medium grid resolution must be ≥ 2, got {resolution}")
        self.kind = kind
        # "native": the fused CPU kernels of medium_native where the tensors allow (CPU float32), "auto" the
        # same, "torch": always this module's code (the kernels' twin)
        self.kernel = kernel
        self.resolution = int(resolution)
        self.sigma_unit = float(sigma_unit)
        self.box_center = torch.as_tensor(np.asarray(box_center, np.float64), dtype=dtype)
        self.box_half = torch.as_tensor(np.asarray(box_half, np.float64), dtype=dtype)
        up = np.asarray(up, np.float64)
        self.up = torch.as_tensor(up / max(np.linalg.norm(up), 1e-12), dtype=dtype)  # unit, world frame
        n_sigma = 6 if kind == "water" else 3
        self.channels = n_sigma + 3 + 3 + 4  # σ's, albedo, SGGX log-scales, SGGX quaternion
        r = self.resolution
        grid = torch.zeros(r, r, r, self.channels, dtype=torch.float64)  # [x, y, z, channel]
        sigma = np.maximum(np.asarray(init.sigma, np.float64), 1e-8) / self.sigma_unit
        grid[..., 0:3] = torch.as_tensor(np.log(sigma))
        if kind == "water":
            back = np.maximum(np.asarray(init.sigma_back or init.sigma, np.float64), 1e-8) / self.sigma_unit
            grid[..., 3:6] = torch.as_tensor(np.log(back))
        albedo = min(max(float(init.albedo), 1e-4), 1 - 1e-4)
        grid[..., n_sigma:n_sigma + 3] = math.log(albedo / (1 - albedo))
        grid[..., n_sigma + 6] = 1.0  # identity quaternion (w = 1): isotropic microflakes
        ambient = np.maximum(np.asarray(init.airlight, np.float64), 1e-4) / albedo
        sun = np.asarray(init.sun_dir, np.float64)
        sun = sun / max(np.linalg.norm(sun), 1e-12)
        bg = np.clip(np.asarray(init.background, np.float64), 1e-3, 1 - 1e-3)
        self.params = torch.nn.ParameterDict({
            "grid": torch.nn.Parameter(grid.to(dtype).contiguous()),  # [R, R, R, C], axes x, y, z of the box
            # one log-scale per extinction channel over the whole field (fog: σ_t; water: σ_D then σ_B)
            "log_sigma_scale": torch.nn.Parameter(torch.zeros(n_sigma, dtype=dtype)),
            # the extinction's height rate k: σ ∝ e^{−k h} with h the height above the box centre along ``up``
            # (in units of σ_unit, i.e. per scene extent); 0 is a medium with no global trend in height
            "height_rate": torch.nn.Parameter(torch.zeros(1, dtype=dtype)),
            "log_ambient": torch.nn.Parameter(torch.as_tensor(np.log(ambient), dtype=dtype)),
            "log_sun": torch.nn.Parameter(torch.as_tensor(np.log(np.maximum(ambient * init.sun_fraction, 1e-30)),
                                                         dtype=dtype)),
            "sun_dir": torch.nn.Parameter(torch.as_tensor(sun, dtype=dtype)),
            "background_logit": torch.nn.Parameter(torch.as_tensor(np.log(bg / (1 - bg)), dtype=dtype)),
        })
        if self.veil:  # log κ, fog's veil extinction over its direct one per channel (0: κ = 1)
            ratio = np.clip(np.asarray(init.veil_ratio, np.float64), 1e-3, 1e3)
            self.params["log_veil_ratio"] = torch.nn.Parameter(torch.as_tensor(np.log(ratio), dtype=dtype))
        if self.phase == "mixture":  # w = sigmoid(m), g = 0.95 tanh(γ)
            w, g = float(init.phase_weight), float(init.phase_g)
            self.params["phase_weight_logit"] = torch.nn.Parameter(torch.tensor([math.log(w / (1 - w))], dtype=dtype))
            self.params["phase_g_raw"] = torch.nn.Parameter(torch.tensor([math.atanh(g / HG_G_MAX)], dtype=dtype))

    # ---- moving and saving ----
    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> "MediumField":
        for k in list(self.params.keys()):
            value = self.params[k].detach()
            self.params[k] = torch.nn.Parameter(value.to(device=device, dtype=dtype or value.dtype))
        self.box_center = self.box_center.to(device=device, dtype=dtype or self.box_center.dtype)
        self.box_half = self.box_half.to(device=device, dtype=dtype or self.box_half.dtype)
        self.up = self.up.to(device=device, dtype=dtype or self.up.dtype)
        return self

    def state_dict(self) -> dict:
        return {"params": {k: v.detach().clone() for k, v in self.params.items()},
                "box_center": self.box_center.clone(), "box_half": self.box_half.clone(), "up": self.up.clone(),
                "sigma_unit": self.sigma_unit, "kind": self.kind, "resolution": self.resolution,
                "veil_ratio": self.veil, "phase": self.phase, "light": self.light}

    def load_state_dict(self, state: dict) -> None:
        if state["kind"] != self.kind or int(state["resolution"]) != self.resolution:
            raise ValueError(f"medium state is {state['kind']}/{state['resolution']}³, this field is "
                             f"{self.kind}/{self.resolution}³")
        # states saved before these options are today's field: no veil ratio, the SGGX phase, no τ_l
        saved = (bool(state.get("veil_ratio", False)), state.get("phase", "sggx"), state.get("light", "off"))
        if saved != (self.veil, self.phase, self.light):
            raise ValueError(f"medium state has (veil ratio, phase, light transmittance) {saved}, this field "
                             f"{(self.veil, self.phase, self.light)}")
        device = self.params["grid"].device
        for k, v in state["params"].items():
            self.params[k] = torch.nn.Parameter(v.to(device).clone().contiguous())
        self.box_center = state["box_center"].to(device)
        self.box_half = state["box_half"].to(device)
        if "up" in state:  # fields saved before the height rate keep the one they were built with (k = 0)
            self.up = state["up"].to(device)
        self.sigma_unit = float(state["sigma_unit"])

    # ---- global lights ----
    @property
    def ambient(self) -> Tensor:  # [3]
        return torch.exp(self.params["log_ambient"])

    @property
    def sun_radiance(self) -> Tensor:  # [3]
        return torch.exp(self.params["log_sun"])

    @property
    def sun_direction(self) -> Tensor:  # [3] unit, toward the light
        d = self.params["sun_dir"]
        return d / d.norm().clamp_min(1e-12)

    @property
    def background(self) -> Tensor:  # [3]
        return torch.sigmoid(self.params["background_logit"])

    @property
    def veil_ratio(self) -> Tensor | None:  # [3] κ = σ_B / σ_D of fog, None without the option
        return torch.exp(self.params["log_veil_ratio"]) if self.veil else None

    @property
    def phase_weight(self) -> Tensor | None:  # [1] w of the mixture, None for the SGGX phase alone
        return torch.sigmoid(self.params["phase_weight_logit"]) if self.phase == "mixture" else None

    @property
    def phase_g(self) -> Tensor | None:  # [1] g of the mixture's Henyey–Greenstein lobe
        return HG_G_MAX * torch.tanh(self.params["phase_g_raw"]) if self.phase == "mixture" else None

    def light_path(self) -> Tensor | None:  # [1] ℓ of τ_l = exp(−σ_D ℓ) (module docstring), None without it
        """ℓ, world units: the height trend's rate along the light a = k μ σ_unit, over the box's diagonal."""
        if self.light == "off":
            return None
        rate = self.params["height_rate"] * (self.sun_direction @ self.up) * self.sigma_unit
        return light_path_length(rate, 2.0 * float(self.box_half.norm()))

    # ---- the field ----
    def native(self) -> bool:
        """Whether the native kernels evaluate this field now (``kernel`` and where the grid lives)."""
        return self.kernel in ("native", "auto") and medium_native.usable(self.params["grid"])

    def grid_coords(self, points: Tensor) -> Tensor:  # [P, 3] world -> [P, 3] in [-1, 1]
        y = (points - self.box_center) / self.box_half
        return contract(y) / 2

    def query(self, points: Tensor) -> MediumPoint:  # [P, 3]
        """Trilinear lookup of the raw grid at world points, decoded (see the module docstring)."""
        grid = self.params["grid"]
        points = points.to(grid.dtype)
        return self.decode(trilinear(grid, self.grid_coords(points)), self.height_term(points))

    def height_term(self, points: Tensor) -> Tensor:  # [P, 3] world -> [P, 1] log-factor −k h
        """−k h, h the height of the points above the box centre along ``up`` in units of 1/σ_unit (scene
        extents). Clamped to [−HEIGHT_LOG_MAX, HEIGHT_LOG_MAX]: rays far below the centre (into the
        ground, where surfaces end them anyway) or far above it cannot overflow the extinction."""
        height = ((points - self.box_center) @ self.up)[:, None] * self.sigma_unit
        return (-self.params["height_rate"] * height).clamp(-HEIGHT_LOG_MAX, HEIGHT_LOG_MAX)

    def decode(self, raw: Tensor, height_term: Tensor | float = 0.0) -> MediumPoint:  # [P, C] raw -> decoded
        scale = self.params["log_sigma_scale"]
        sigma_direct = self.sigma_unit * torch.exp(raw[:, 0:3] + scale[0:3] + height_term)
        off = 3
        if self.kind == "water":
            sigma_back = self.sigma_unit * torch.exp(raw[:, 3:6] + scale[3:6] + height_term)
            off = 6
        elif self.veil:
            sigma_back = sigma_direct * self.veil_ratio  # κ = 1: the same numbers (a product with 1.0)
        else:
            sigma_back = sigma_direct
        return MediumPoint(sigma_direct=sigma_direct, sigma_back=sigma_back,
                           albedo=torch.sigmoid(raw[:, off:off + 3]),
                           sggx_log_scales=raw[:, off + 3:off + 6], sggx_quats=raw[:, off + 6:off + 10])

    def inscatter(self, point: MediumPoint, omega_out: Tensor) -> Tensor:  # omega_out [..., 3] -> L_s [..., 3]
        """L_s = ρ (L_amb + E τ_l f_p(ω_l → ω_o | S)); shapes broadcast as in `sggx_phase` (points [P, 1, ·]
        against view directions [P, V, 3] give every point toward every view)."""
        omega_in = self.sun_direction
        phase = sggx_phase(point.sggx_log_scales, point.sggx_quats, omega_in, omega_out)
        if self.phase == "mixture":
            w = self.phase_weight
            cos_theta = -(omega_out * omega_in).sum(-1)  # light travels along −ω_i, leaves toward ω_o
            phase = (1 - w) * phase + w * hg_phase(self.phase_g, cos_theta)
        sun = self.sun_radiance * phase[..., None]
        if self.light != "off":
            sun = sun * torch.exp(-point.sigma_direct * self.light_path())
        return point.albedo * (self.ambient + sun)

    def radiance(self, points: Tensor, omega_out: Tensor) -> Tensor:  # [P, 3], [P, V, 3] unit -> [P, V, 3]
        """L_s at each point toward each of its V directions (the points and directions are constants)."""
        if self.native():
            return medium_native.radiance(self, points, omega_out)
        point = self.query(points.detach())
        per_point = MediumPoint(**{name: getattr(point, name)[:, None] for name in MediumPoint.__dataclass_fields__})
        return self.inscatter(per_point, omega_out.detach())

    def integrate(
        self,
        origins: Tensor,  # [R, 3]
        dirs: Tensor,  # [R, 3] unit
        t_nodes: Tensor,  # [R, K+1] increasing distances, t_0 = 0 for integrals from the camera
    ) -> RayIntegrals:
        """Transmittances and in-scattered radiance at every node (midpoint rule per interval). The native
        kernel treats the rays as constants (every caller's are); this code also differentiates in them."""
        if self.native():
            trans_d, trans_b, scatter = medium_native.integrate(self, origins, dirs, t_nodes)
            return RayIntegrals(trans_direct=trans_d, trans_back=trans_b, scatter=scatter)
        num_rays, num_nodes = t_nodes.shape
        mids = 0.5 * (t_nodes[:, 1:] + t_nodes[:, :-1])  # [R, K]
        delta = (t_nodes[:, 1:] - t_nodes[:, :-1])[..., None]  # [R, K, 1]
        points = origins[:, None, :] + mids[..., None] * dirs[:, None, :]
        point = self.query(points.reshape(-1, 3))
        omega_out = (-dirs)[:, None, :].expand(num_rays, num_nodes - 1, 3).reshape(-1, 3)
        radiance = self.inscatter(point, omega_out).view(num_rays, num_nodes - 1, 3)
        sigma_d = point.sigma_direct.view(num_rays, num_nodes - 1, 3)
        sigma_b = point.sigma_back.view(num_rays, num_nodes - 1, 3)
        zeros = t_nodes.new_zeros(num_rays, 1, 3)
        optical_b = torch.cat([zeros, torch.cumsum(sigma_b * delta, dim=1)], dim=1)
        trans_b = torch.exp(-optical_b)
        if self.kind == "water" or self.veil:
            trans_d = torch.exp(-torch.cat([zeros, torch.cumsum(sigma_d * delta, dim=1)], dim=1))
        else:
            trans_d = trans_b
        # 1 − exp(−σΔ) = −expm1(−σΔ), accurate for thin intervals
        increment = trans_b[:, :-1] * (-torch.expm1(-sigma_b * delta)) * radiance
        scatter = torch.cat([zeros, torch.cumsum(increment, dim=1)], dim=1)
        return RayIntegrals(trans_direct=trans_d, trans_back=trans_b, scatter=scatter)

    # ---- what the model reports ----
    def inner_nodes(self) -> MediumPoint:  # the field decoded at the grid nodes inside the scene box
        r = self.resolution
        grid = self.params["grid"]
        axis = torch.linspace(-2, 2, r, device=grid.device, dtype=grid.dtype)
        inside = (axis.abs() <= 1 + 1e-6).nonzero().flatten()
        sub = grid[inside][:, inside][:, :, inside]
        a = axis[inside]
        box = torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1).reshape(-1, 3)  # in [-1, 1]³
        points = self.box_center + box * self.box_half
        return self.decode(sub.reshape(-1, self.channels), self.height_term(points))

    def airlight(self) -> Tensor:  # [3]
        """Â_c = L_amb,c · Σ σ_B,c ρ_c / Σ σ_B,c over the nodes inside the box (module docstring)."""
        point = self.inner_nodes()
        weights = point.sigma_back
        return self.ambient * (weights * point.albedo).sum(0) / weights.sum(0).clamp_min(1e-20)

    def mean_sigma(self) -> tuple[Tensor, Tensor]:  # ([3], [3]) mean σ_D and σ_B inside the box
        point = self.inner_nodes()
        return point.sigma_direct.mean(0), point.sigma_back.mean(0)

