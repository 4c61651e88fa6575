"""Haze-lines colour consistency across views (SPEC §3, L_HL), as a pure function of tensors."""

from __future__ import annotations

import torch
from torch import Tensor


def _masked(values: Tensor, valid: Tensor) -> Tensor:  # [A, V, C], [A, V] -> [A, V, C]
    """Zero where invalid; torch.where (not a product) so that even inf/NaN garbage cannot leak through."""
    return torch.where(valid[..., None], values, torch.zeros((), dtype=values.dtype, device=values.device))


def haze_line_loss(
    observed: Tensor,  # [A, V, 3] photo colour I_v(x) at anchor x's pixel in view v
    clean: Tensor,  # [A, V, 3] clean render Ĵ_v at that pixel (entries may be constants, e.g. cached)
    transmission: Tensor,  # [A, V, 3] τ_v(x), direct-signal transmittance camera v -> x (α_v(x) for fog)
    backscatter: Tensor,  # [A, V, 3] S_v(x) = (1 − τ_B,v(x)) A_v, in-scattered radiance camera v -> x
    valid: Tensor,  # [A, V] bool, which (anchor, view) entries exist (tracks differ in length)
) -> Tensor:  # []
    """Distance of each observation from the haze line of one clean colour shared by the anchor's views:

        J(x)   = 1/|V(x)| Σ_{v ∈ V(x)} Ĵ_v(x)
        r_v(x) = I_v(x) − τ_v(x) J(x) − S_v(x)
        L_HL   = 1/|X| Σ_{x ∈ X} 1/|V(x)| Σ_{v ∈ V(x)} ‖r_v(x)‖²        (‖·‖² summed over RGB)

    with V(x) the valid views of anchor x and X the anchors with at least one. For fog S_v = (1 − α_v) A_v,
    so r_v = I_v − A_v − α_v (J − A_v) as in SPEC; for water τ is the direct-signal transmittance τ_D and
    S_v uses τ_B. Invalid entries are ignored in value and gradient, whatever (finite) they hold; with no
    valid anchor the result is a zero still connected to the inputs' graph.
    """
    if valid.dim() != 2 or valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool [A, V], got {valid.dtype} {list(valid.shape)}")
    expected = (*valid.shape, 3)
    for name, t in (("observed", observed), ("clean", clean), ("transmission", transmission),
                    ("backscatter", backscatter)):
        if tuple(t.shape) != expected:
            raise ValueError(f"{name} must be [A, V, 3] = {list(expected)}, got {list(t.shape)}")
    counts = valid.sum(dim=1).to(clean.dtype)  # [A]
    # masking the inputs first keeps garbage in invalid entries out of every later op and its gradient
    observed, clean, transmission, backscatter = (_masked(t, valid)
                                                  for t in (observed, clean, transmission, backscatter))
    shared_clean = clean.sum(dim=1) / counts.clamp_min(1)[:, None]  # [A, 3]
    # zero in invalid entries, since every input is zero there
    residual = observed - transmission * shared_clean[:, None] - backscatter  # [A, V, 3]
    per_anchor = (residual * residual).sum(dim=(1, 2)) / counts.clamp_min(1)  # [A]
    anchors = (counts > 0).sum().clamp_min(1)
    # anchors without views add an exact 0 to the sum, so no anchor at all yields a connected 0
    return per_anchor.sum() / anchors
