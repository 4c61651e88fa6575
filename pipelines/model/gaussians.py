"""3D Gaussian parameters: the raw tensors, their activations, SH colour, and PLY conversion.

Raw (optimised) parameters, the same quantities as a 3DGS PLY file stores:

    means [N, 3]            world position
    sh_dc [N, 3]            degree-0 SH coefficient per channel
    sh_rest [N, 15, 3]      degree 1..3 coefficients (band-major, channel last)
    opacity_logits [N]      opacity = sigmoid(logit)
    log_scales [N, 3]       scale = exp(log_scale), standard deviations along the local axes
    quats [N, 4]            rotation (w, x, y, z), normalised by the rasterizer

Colour toward a camera (the 3DGS convention): rgb = max(0.5 + Σ_{l ≤ degree, m} c_lm Y_lm(d), 0) with d the
unit direction from the camera centre to the mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..io.ply import SH_C0, GaussianPly, rgb_to_sh_dc

MAX_SH_DEGREE = 3
PARAM_NAMES = ("means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats")

# Real spherical-harmonic normalisation constants (Condon–Shortley phase as in 3DGS), bands 1..3.
SH_C1 = 0.4886025119029199  # sqrt(3 / 4π)
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)


@dataclass(frozen=True)
class GaussianLearningRates:
    """3DGS rates (SPEC §5); ``means`` is multiplied by the scene extent and decays to ``means_final``."""

    means: float = 1.6e-4
    means_final: float = 1.6e-6
    sh_dc: float = 2.5e-3
    sh_rest: float = 2.5e-3 / 20  # 3DGS: higher SH bands learn 20× slower than the DC term
    opacity: float = 5e-2
    scales: float = 5e-3
    quats: float = 1e-3
    background: float = 1e-2  # the learned background colour (not a 3DGS parameter)


def scene_extent(dataset) -> float:
    """3DGS's scene extent: 1.1 × the radius of the camera centres around their mean."""
    return 1.1 * float(dataset.scene_radius)


def num_sh_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def sh_basis(degree: int, dirs: Tensor) -> Tensor:  # [N, 3] unit vectors -> [N, (degree+1)^2]
    """Real SH basis values Y_lm(d) for l ≤ degree, in the 3DGS coefficient order."""
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"SH degree must be 0..{MAX_SH_DEGREE}, got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            SH_C2[0] * xy,
            SH_C2[1] * yz,
            SH_C2[2] * (2 * zz - xx - yy),
            SH_C2[3] * xz,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * xy * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def sh_to_rgb(
    sh_dc: Tensor,  # [N, 3]
    sh_rest: Tensor,  # [N, K, 3], K >= (degree+1)^2 - 1
    dirs: Tensor,  # [N, 3] unit view directions (camera centre -> mean)
    degree: int,
) -> Tensor:  # [N, 3]
    """rgb = max(0.5 + Σ_lm c_lm Y_lm(d), 0) over bands l ≤ degree (higher stored bands are ignored)."""
    k = num_sh_coeffs(degree) - 1
    if sh_rest.shape[1] < k:
        raise ValueError(f"degree {degree} needs {k} sh_rest coefficients, have {sh_rest.shape[1]}")
    basis = sh_basis(degree, dirs)  # [N, k + 1]
    value = basis[:, :1] * sh_dc
    if k:
        value = value + (basis[:, 1:, None] * sh_rest[:, :k]).sum(dim=1)
    return (value + 0.5).clamp_min(0.0)


def params_from_ply(ply: GaussianPly, sh_degree: int = MAX_SH_DEGREE) -> dict[str, Tensor]:
    """Raw float32 tensors from a PLY; sh_rest is zero-padded (or cut) to ``sh_degree``."""
    n = len(ply)
    k = num_sh_coeffs(sh_degree) - 1
    rest = np.zeros((n, k, 3), np.float32)
    have = min(k, ply.sh_rest.shape[1] if ply.sh_rest.ndim == 3 else 0)
    if have:
        rest[:, :have] = ply.sh_rest[:, :have]
    arrays = {
        "means": ply.means, "sh_dc": ply.sh_dc, "sh_rest": rest, "opacity_logits": ply.opacity_logits,
        "log_scales": ply.log_scales, "quats": ply.quats,
    }
    return {name: torch.tensor(np.asarray(a, np.float32).copy()) for name, a in arrays.items()}


def params_to_ply(params: dict[str, Tensor]) -> GaussianPly:
    """The 3DGS PLY record of raw parameters (normals written as zeros, as 3DGS does)."""
    arrays = {name: params[name].detach().cpu().float().numpy() for name in PARAM_NAMES}
    n = arrays["means"].shape[0]
    return GaussianPly(
        means=arrays["means"], normals=np.zeros((n, 3), np.float32), sh_dc=arrays["sh_dc"],
        sh_rest=arrays["sh_rest"], opacity_logits=arrays["opacity_logits"],
        log_scales=arrays["log_scales"], quats=arrays["quats"],
    )


def check_params(params: dict[str, Tensor]) -> int:
    """Assert the shapes of a parameter set; returns N."""
    n = params["means"].shape[0]
    k = params["sh_rest"].shape[1]
    expected = {
        "means": (n, 3), "sh_dc": (n, 3), "sh_rest": (n, k, 3), "opacity_logits": (n,),
        "log_scales": (n, 3), "quats": (n, 4),
    }
    for name, shape in expected.items():
        if tuple(params[name].shape) != shape:
            raise ValueError(f"Gaussian parameter {name} must be {list(shape)}, got {list(params[name].shape)}")
    return n


def opacity(params: dict[str, Tensor]) -> Tensor:  # [N]
    return torch.sigmoid(params["opacity_logits"])


def scales(params: dict[str, Tensor]) -> Tensor:  # [N, 3]
    return torch.exp(params["log_scales"])


INITIAL_OPACITY = 0.1  # of every seed Gaussian (3DGS)


def initial_gaussians(xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray, sh_degree: int = 3) -> GaussianPly:
    """3DGS initialisation from coloured points: one Gaussian per point, isotropic with the scale of the mean
    distance to its 3 nearest neighbours, opacity INITIAL_OPACITY, the colour in the DC term (`seed` documents it)."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    k = min(3, n - 1)
    dist, _ = cKDTree(xyz).query(xyz, k=k + 1)  # first neighbour is the point itself
    mean_dist = np.maximum(dist[:, 1:].mean(axis=1), 1e-7)
    n_rest = (sh_degree + 1) ** 2 - 1
    logit = np.log(INITIAL_OPACITY / (1 - INITIAL_OPACITY))
    return GaussianPly(
        means=xyz.astype(np.float32),
        normals=normals.astype(np.float32),
        sh_dc=rgb_to_sh_dc(rgb).astype(np.float32),
        sh_rest=np.zeros((n, n_rest, 3), np.float32),
        opacity_logits=np.full(n, logit, np.float32),
        log_scales=np.repeat(np.log(mean_dist)[:, None], 3, axis=1).astype(np.float32),
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
    )
