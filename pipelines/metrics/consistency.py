"""Multi-view consistency metrics (SPEC §6): ΔPSNR, colour variance and depth variance at SfM anchors."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

MIN_VIEWS = 3  # anchors seen in fewer views are left out of Color Var. and Depth Var.


def delta_psnr(psnrs: Sequence[float]) -> dict[str, float]:
    """ΔPSNR = max_v PSNR_v − min_v PSNR_v over the test views, reported with the population std
    sqrt(1/N Σ_v (PSNR_v − mean)²)."""
    values = [float(p) for p in psnrs]
    if not values:
        raise ValueError("delta_psnr needs at least one PSNR")
    mean = math.fsum(values) / len(values)
    return {"delta_psnr": max(values) - min(values),
            "psnr_std": math.sqrt(math.fsum((p - mean) ** 2 for p in values) / len(values))}


def _check_anchor_samples(samples: Tensor, valid: Tensor, name: str) -> None:
    if valid.dim() != 2 or valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool [A, V], got {valid.dtype} {list(valid.shape)}")
    if tuple(samples.shape) != (*valid.shape, 3):
        raise ValueError(f"{name} must be [A, V, 3] = {[*valid.shape, 3]}, got {list(samples.shape)}")


def _spread(
    samples: Tensor,  # [A, V, 3]
    valid: Tensor,  # [A, V] bool
    min_views: int,
) -> tuple[Tensor, Tensor]:  # ([A', V, 3] deviations from the per-anchor mean, [A'] view counts)
    """Deviations from each anchor's mean over its valid views, for the anchors with ≥ min_views of them."""
    if min_views < 1:
        raise ValueError(f"min_views must be at least 1, got {min_views}")
    counts = valid.sum(dim=1)
    keep = counts >= min_views
    values = samples.detach().to(torch.float64)[keep]  # float64: variances of near-equal values cancel
    views = valid[keep][..., None]
    counts = counts[keep].to(torch.float64)
    values = torch.where(views, values, torch.zeros((), dtype=torch.float64, device=values.device))
    mean = values.sum(dim=1) / counts[:, None]
    return torch.where(views, values - mean[:, None], torch.zeros_like(values)), counts


def color_variance(
    samples: Tensor,  # [A, V, 3] clean render Ĵ_v at each anchor's pixel in view v
    valid: Tensor,  # [A, V] bool, which views observe the anchor
    min_views: int = MIN_VIEWS,
) -> float:
    """Color Var. = 1/|X| Σ_{x ∈ X} 1/3 Σ_c 1/|V(x)| Σ_{v ∈ V(x)} (Ĵ_v,c(x) − J̄_c(x))²,

    the population variance across views per channel, X the anchors with |V(x)| ≥ min_views; nan if none.
    """
    _check_anchor_samples(samples, valid, "samples")
    deviation, counts = _spread(samples, valid, min_views)
    if counts.numel() == 0:
        return float("nan")
    per_anchor = (deviation * deviation).sum(dim=1) / counts[:, None]  # [A', 3]
    return float(per_anchor.mean())


def backproject(
    depth: Tensor,  # [P] view-space z depth
    pixels: Tensor,  # [P, 2] COLMAP pixel coordinates (x, y); the top-left pixel's centre is (0.5, 0.5)
    K: Tensor,  # [3, 3] intrinsics
    cam_from_world: Tensor,  # [4, 4] or [3, 4] world-to-camera [R | t], OpenCV axes
) -> Tensor:  # [P, 3] world points
    """X_cam = z · K⁻¹ (x, y, 1)ᵀ,  X_world = Rᵀ (X_cam − t).

    COLMAP's projection is u = f_x X/Z + c_x on the continuous image plane whose origin is the top-left
    pixel's corner, so pixel coordinates are used as given (no half-pixel shift).
    """
    if depth.dim() != 1:
        raise ValueError(f"depth must be [P], got {list(depth.shape)}")
    if tuple(pixels.shape) != (depth.shape[0], 2):
        raise ValueError(f"pixels must be [P, 2] = {[depth.shape[0], 2]}, got {list(pixels.shape)}")
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be [3, 3], got {list(K.shape)}")
    if tuple(cam_from_world.shape) not in ((4, 4), (3, 4)):
        raise ValueError(f"cam_from_world must be [4, 4] or [3, 4], got {list(cam_from_world.shape)}")
    dtype = torch.promote_types(torch.promote_types(depth.dtype, pixels.dtype),
                                torch.promote_types(K.dtype, cam_from_world.dtype))
    depth, pixels, K, cam_from_world = (t.to(dtype) for t in (depth, pixels, K, cam_from_world))
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    homogeneous = torch.cat([pixels, torch.ones_like(pixels[:, :1])], dim=1)  # [P, 3]
    rays = torch.linalg.solve(K, homogeneous.T).T  # [P, 3], K⁻¹ (x, y, 1) with z = 1
    points_cam = depth[:, None] * rays
    return (points_cam - translation) @ rotation  # row-vector form of Rᵀ (X − t)


def depth_variance(
    points: Tensor,  # [A, V, 3] anchor's pixel depth back-projected to world space in each view
    valid: Tensor,  # [A, V] bool, which views observe the anchor
    scene_scale: float,  # radius of the camera centres around their mean
    min_views: int = MIN_VIEWS,
) -> float:
    """Depth Var. = 1/|X| Σ_{x ∈ X} 1/|V(x)| Σ_{v ∈ V(x)} ‖p_v(x) − p̄(x)‖² / scene_scale²,

    p̄(x) the centroid of the anchor's back-projected points, X the anchors with |V(x)| ≥ min_views; nan if
    none. Dividing by scene_scale² makes scenes of different size comparable.
    """
    _check_anchor_samples(points, valid, "points")
    if not (math.isfinite(scene_scale) and scene_scale > 0):
        raise ValueError(f"scene_scale must be positive and finite, got {scene_scale}")
    deviation, counts = _spread(points, valid, min_views)
    if counts.numel() == 0:
        return float("nan")
    per_anchor = (deviation * deviation).sum(dim=(1, 2)) / counts  # [A']
    return float(per_anchor.mean()) / (scene_scale * scene_scale)
