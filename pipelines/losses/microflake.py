"""Microflake scattering consistency across views (SPEC §3, L_MF), as a pure function of tensors."""

from __future__ import annotations

import torch
from torch import Tensor

MIN_VIEWS = 2  # a spread across views needs at least two of them


def microflake_consistency(
    radiance: Tensor,  # [P, V, 3] in-scattered radiance L_s(x, ω_o,v) at medium point x toward camera v
    valid: Tensor,  # [P, V] bool, views in which x lies in front of the surface (depth test passed)
) -> Tensor:  # []
    """Spread of the in-scattered radiance of one medium point over the views that see it:

        L̄(x) = 1/|V(x)| Σ_{v ∈ V(x)} L_v(x)
        L_MF = 1/|X| Σ_{x ∈ X} 1/|V(x)| Σ_{v ∈ V(x)} ‖L_v(x) − L̄(x)‖²        (‖·‖² summed over RGB)

    with V(x) the valid views of x and X the points with |V(x)| ≥ 2. Invalid entries are ignored in value
    and gradient; with no qualifying point the result is a zero still connected to the graph.
    """
    if valid.dim() != 2 or valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool [P, V], got {valid.dtype} {list(valid.shape)}")
    if tuple(radiance.shape) != (*valid.shape, 3):
        raise ValueError(f"radiance must be [P, V, 3] = {[*valid.shape, 3]}, got {list(radiance.shape)}")
    counts = valid.sum(dim=1)  # [P]
    used = counts >= MIN_VIEWS  # [P]
    views = (valid & used[:, None])[..., None]  # [P, V, 1]
    zero = torch.zeros((), dtype=radiance.dtype, device=radiance.device)
    # torch.where (not a product) keeps whatever invalid entries hold out of the value and the gradient
    radiance = torch.where(views, radiance, zero)
    weights = counts.clamp_min(1).to(radiance.dtype)[:, None]  # [P, 1]
    mean_radiance = radiance.sum(dim=1) / weights  # [P, 3]
    deviation = torch.where(views, radiance - mean_radiance[:, None], zero)  # [P, V, 3]
    per_point = (deviation * deviation).sum(dim=(1, 2)) / weights[:, 0]  # [P], 0 for excluded points
    return per_point.sum() / used.sum().clamp_min(1)
