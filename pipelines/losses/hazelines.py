"""Haze-lines colour consistency across views (SPEC §3, L_HL), as pure functions of tensors.

`haze_line_loss` is the form SPEC §3 specifies (the least-squares shared colour J* and a pull of each
view's clean render onto it); `haze_line_loss_paper` is the paper's literal form (J = the mean of the
views' clean renders, the haze-line residual only), kept for ``--hl-form paper``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _masked(values: Tensor, valid: Tensor) -> Tensor:  # [A, V, C], [A, V] -> [A, V, C]
    """Zero where invalid; torch.where (not a product) so that even inf/NaN garbage cannot leak through."""
    return torch.where(valid[..., None], values, torch.zeros((), dtype=values.dtype, device=values.device))


MIN_VIEWS = 2  # a shared colour is a constraint only where at least two views see the anchor
DENOMINATOR_EPS = 1e-6  # Σ_v α_v² below this (a medium that hides the anchor in every view): J* is 0


def _check(observed: Tensor, clean: Tensor, transmission: Tensor, backscatter: Tensor, valid: Tensor) -> None:
    if valid.dim() != 2 or valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool [A, V], got {valid.dtype} {list(valid.shape)}")
    expected = (*valid.shape, 3)
    for name, t in (("observed", observed), ("clean", clean), ("transmission", transmission),
                    ("backscatter", backscatter)):
        if tuple(t.shape) != expected:
            raise ValueError(f"{name} must be [A, V, 3] = {list(expected)}, got {list(t.shape)}")


def shared_clean_colour(
    observed: Tensor,  # [A, V, 3] I_v(x)
    transmission: Tensor,  # [A, V, 3] α_v(x)
    backscatter: Tensor,  # [A, V, 3] S_v(x) = (1 − α_v) A_v for fog
    valid: Tensor,  # [A, V] bool
) -> Tensor:  # [A, 3], detached
    """The clean colour that best explains every view's photo of the anchor through its own medium,

        J*(x) = Σ_v α_v (I_v − S_v) / Σ_v α_v²      (per channel, over the valid views)

    the minimiser of Σ_v ‖I_v − S_v − α_v J‖², clipped to [0, 1]. The objective is a separate convex
    parabola per channel, so the clipped value is also the minimiser over J ∈ [0, 1]³. Detached: the
    term moves the medium and the clean renders toward J*, not J* toward them.
    """
    with torch.no_grad():
        alpha = _masked(transmission, valid)
        signal = _masked(observed - backscatter, valid)
        numerator = (alpha * signal).sum(dim=1)
        denominator = (alpha * alpha).sum(dim=1)
        shared = torch.where(denominator > DENOMINATOR_EPS, numerator / denominator.clamp_min(DENOMINATOR_EPS),
                             torch.zeros_like(numerator))
        return shared.clamp(0.0, 1.0)


def haze_line_loss(
    observed: Tensor,  # [A, V, 3] photo colour I_v(x) at anchor x's pixel in view v
    clean: Tensor,  # [A, V, 3] clean render Ĵ_v at that pixel (entries may be constants, e.g. cached)
    transmission: Tensor,  # [A, V, 3] α_v(x) = τ_v(x), direct-signal transmittance camera v -> x
    backscatter: Tensor,  # [A, V, 3] S_v(x) = (1 − τ_B,v(x)) A_v, in-scattered radiance camera v -> x
    valid: Tensor,  # [A, V] bool, which (anchor, view) entries exist
) -> Tensor:  # []
    """L_HL of SPEC §3: with J*(x) the anchor's least-squares shared colour (`shared_clean_colour`),

        L_HL = 1/|X| Σ_{x ∈ X} 1/|V(x)| Σ_{v ∈ V(x)} [ ‖I_v − S_v − α_v J*‖² + α_v² ‖Ĵ_v − J*‖² ]

    (‖·‖² summed over RGB; for fog I_v − S_v − α_v J* = I_v − A_v − α_v (J* − A_v)), X the anchors with at
    least MIN_VIEWS valid views. The first part's gradient reaches the medium (α_v, S_v), the second part's
    the clean renders, weighted by how much of the surface each view sees (α_v²). Invalid entries are
    ignored in value and gradient; with no qualifying anchor the result is a zero connected to the graph.
    """
    _check(observed, clean, transmission, backscatter, valid)
    counts = valid.sum(dim=1)  # [A]
    valid = valid & (counts >= MIN_VIEWS)[:, None]
    counts = valid.sum(dim=1).to(clean.dtype)
    observed, clean, transmission, backscatter = (_masked(t, valid)
                                                  for t in (observed, clean, transmission, backscatter))
    shared = shared_clean_colour(observed, transmission, backscatter, valid)[:, None]  # [A, 1, 3]
    line = observed - backscatter - transmission * shared  # [A, V, 3], zero in invalid entries
    pull = transmission * (clean - shared)  # α_v (Ĵ_v − J*), zero in invalid entries (α_v is zero there)
    per_anchor = ((line * line).sum(dim=(1, 2)) + (pull * pull).sum(dim=(1, 2))) / counts.clamp_min(1)
    anchors = (counts > 0).sum().clamp_min(1)
    return per_anchor.sum() / anchors


def haze_line_loss_paper(
    observed: Tensor,  # [A, V, 3] photo colour I_v(x) at anchor x's pixel in view v
    clean: Tensor,  # [A, V, 3] clean render Ĵ_v at that pixel (entries may be constants, e.g. cached)
    transmission: Tensor,  # [A, V, 3] τ_v(x), direct-signal transmittance camera v -> x (α_v(x) for fog)
    backscatter: Tensor,  # [A, V, 3] S_v(x) = (1 − τ_B,v(x)) A_v, in-scattered radiance camera v -> x
    valid: Tensor,  # [A, V] bool, which (anchor, view) entries exist (tracks differ in length)
) -> Tensor:  # []
    """The paper's literal L_HL (``--hl-form paper``): the distance of each observation from the haze line
    of the mean of the views' clean renders,

        J(x)   = 1/|V(x)| Σ_{v ∈ V(x)} Ĵ_v(x)
        r_v(x) = I_v(x) − τ_v(x) J(x) − S_v(x)
        L_HL   = 1/|X| Σ_{x ∈ X} 1/|V(x)| Σ_{v ∈ V(x)} ‖r_v(x)‖²        (‖·‖² summed over RGB)

    with V(x) the valid views of anchor x and X the anchors with at least one. For fog S_v = (1 − α_v) A_v,
    so r_v = I_v − A_v − α_v (J − A_v) as in SPEC; for water τ is the direct-signal transmittance τ_D and
    S_v uses τ_B. Invalid entries are ignored in value and gradient, whatever (finite) they hold; with no
    valid anchor the result is a zero still connected to the inputs' graph.
    """
    _check(observed, clean, transmission, backscatter, valid)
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
