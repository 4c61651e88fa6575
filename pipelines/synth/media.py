"""Participating media between the camera and the surface: clear air, height fog, water.

All three return, per ray, the observed radiance I and the per-channel transmittance t, from the clean
radiance J, the distance s to the surface along the unit ray (inf for a ray that hits nothing), the ray
origin o and direction d, and the sun (direction ω_l toward the light, radiance E).

Fog (height-dependent extinction, grey):

    σ(x) = σ0 · exp(−x_z / H)
    τ(s) = ∫_0^s σ(o + u d) du = σ0 e^{−o_z/H} · s · φ(s d_z / H),   φ(a) = (1 − e^{−a}) / a
    t    = exp(−τ(s_end)),   s_end = s, or the far bound for rays that hit nothing
    I    = J t + A (1 − t) + ρ_sun E f_p(ω_l → −d) Σ_k σ(x_k) e^{−τ(s_k)} T_sun(x_k) Δs
    T_sun(x) = exp(−σ0 H e^{−x_z/H} / l_z)           (sun transmittance through the fog, l_z > 0)

A(1 − t) is the exact ambient in-scattering for any σ(x) (∫ σ e^{−τ} ds = 1 − e^{−τ}); the sun term is
marched with K midpoint samples. Volumetric shadows cast by the geometry are not modelled.

Underwater (SeaThru, z = range along the ray, per channel):

    I = J e^{−β_D z} + B (1 − e^{−β_B z}) + ρ_sun E f_p(ω_l → −d) (1 − e^{−β_B z}),   t = e^{−β_D z}

Phase functions f_p(ω_i → ω_o), ω_i toward the light, ω_o toward the camera (both unit):

    Henyey–Greenstein: (1 − g²) / (4π (1 + g² − 2 g cos θ)^{3/2}),  cos θ = (−ω_i)·ω_o = ω_i · d  (d = −ω_o, the ray)
    SGGX specular microflakes: D(ω_h) / (4 σ(ω_i)),  σ(ω) = sqrt(ωᵀ S ω),
        D(m) = 1 / (π sqrt(det S) (mᵀ S⁻¹ m)²),  ω_h = normalize(ω_i + ω_o)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]


def henyey_greenstein(cos_theta: np.ndarray, g: float) -> np.ndarray:
    """HG phase function of the angle between the light's travel direction and the scattered one."""
    return (1.0 - g * g) / (4.0 * math.pi * np.power(1.0 + g * g - 2.0 * g * cos_theta, 1.5))


def sggx_matrix(params: tuple[float, ...]) -> np.ndarray:
    """(S11, S22, S33, S12, S13, S23) → the symmetric 3×3 SGGX matrix."""
    s11, s22, s33, s12, s13, s23 = params
    return np.array([[s11, s12, s13], [s12, s22, s23], [s13, s23, s33]], float)


def sggx_specular(omega_i: np.ndarray, omega_o: np.ndarray, S: np.ndarray) -> np.ndarray:
    """SGGX specular microflake phase function. omega_i: [3] toward the light; omega_o: [N, 3]."""
    half = omega_o + omega_i
    norm = np.linalg.norm(half, axis=1, keepdims=True)
    half = half / np.maximum(norm, 1e-9)
    S_inv = np.linalg.inv(S)
    quad = np.einsum("ij,jk,ik->i", half, S_inv, half)
    D = 1.0 / (math.pi * math.sqrt(np.linalg.det(S)) * quad * quad)
    sigma_i = math.sqrt(float(omega_i @ S @ omega_i))
    return np.where(norm[:, 0] > 1e-9, D / (4.0 * sigma_i), 0.0)


@dataclass(frozen=True)
class PhaseFunction:
    kind: str                          # "hg" | "sggx"
    g: float                           # HG asymmetry
    sggx: tuple[float, ...]            # SGGX (S11, S22, S33, S12, S13, S23)

    def __call__(self, sun_dir: np.ndarray, d: np.ndarray) -> np.ndarray:
        """f_p(ω_l → −d) for rays d [N, 3]; sun_dir [3] points toward the light."""
        if self.kind == "hg":
            return henyey_greenstein(d @ sun_dir, self.g)
        return sggx_specular(sun_dir, -d, sggx_matrix(self.sggx))


@dataclass(frozen=True)
class ClearMedium:
    """No medium: I = J, t = 1."""

    def composite(self, clean, dist, o, d, sun_dir, sun_color):
        return clean.copy(), np.ones_like(clean)

    @property
    def airlight(self) -> Vec3:
        return (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class FogMedium:
    density: float                     # σ0, extinction at z = 0 (1 / scene unit)
    height_scale: float                # H
    airlight: Vec3                     # A
    sun_scatter: float                 # single-scattering albedo for the sun term (0 switches it off)
    phase: PhaseFunction
    march_steps: int                   # K samples for the sun term
    far: float                         # far bound for rays that hit nothing

    def optical_depth(self, o_z: float, d_z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """τ(s) along rays from height o_z with vertical direction component d_z; s broadcasts against d_z."""
        a = s * d_z / self.height_scale
        small = np.abs(a) < 1e-6
        phi = np.where(small, 1.0 - 0.5 * a, -np.expm1(-a) / np.where(small, 1.0, a))
        return self.density * math.exp(-o_z / self.height_scale) * s * phi

    def composite(self, clean, dist, o, d, sun_dir, sun_color):
        s_end = np.where(np.isfinite(dist), dist, self.far)
        t = np.exp(-self.optical_depth(o[2], d[:, 2], s_end))[:, None]
        observed = clean * t + np.asarray(self.airlight) * (1.0 - t)
        if self.sun_scatter > 0 and self.density > 0 and np.any(np.asarray(sun_color) > 0):
            k = (np.arange(self.march_steps) + 0.5) / self.march_steps
            s_k = s_end[:, None] * k[None, :]                                  # [N, K]
            z_k = o[2] + s_k * d[:, 2:3]
            sigma_k = self.density * np.exp(-z_k / self.height_scale)
            view_t = np.exp(-self.optical_depth(o[2], d[:, 2:3], s_k))
            if sun_dir[2] > 1e-6:
                sun_t = np.exp(-sigma_k * self.height_scale / sun_dir[2])
            else:
                sun_t = np.zeros_like(sigma_k)
            marched = (sigma_k * view_t * sun_t).sum(axis=1) * (s_end / self.march_steps)
            phase = self.phase(sun_dir, d)
            observed = observed + (self.sun_scatter * phase * marched)[:, None] * np.asarray(sun_color)
        return observed, np.repeat(t, 3, axis=1)


@dataclass(frozen=True)
class UnderwaterMedium:
    beta_d: Vec3                       # attenuation of the direct signal, per channel
    beta_b: Vec3                       # back-scatter coefficient, per channel
    veil: Vec3                         # B, veiling light (the airlight of water)
    sun_scatter: float                 # weight of the phase-function (sun) term
    phase: PhaseFunction

    @property
    def airlight(self) -> Vec3:
        return self.veil

    def composite(self, clean, dist, o, d, sun_dir, sun_color):
        z = dist[:, None]
        t = np.exp(-np.asarray(self.beta_d) * z)
        back = -np.expm1(-np.asarray(self.beta_b) * z)
        observed = clean * t + np.asarray(self.veil) * back
        if self.sun_scatter > 0:
            phase = self.phase(sun_dir, d)[:, None]
            observed = observed + self.sun_scatter * phase * np.asarray(sun_color) * back
        return observed, t
