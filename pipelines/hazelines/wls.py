"""Edge-aware weighted-least-squares smoothing of a map (the regularisation of Berman et al. 2016).

    minimise_t  Σ_p w_p (t_p − t̃_p)²  +  λ Σ_{p~q} (t_p − t_q)² / (‖I_p − I_q‖² + ε)

over 4-neighbours p~q, with data weights w_p in [0, 1] and the guide image I: the map follows t̃ where it
is reliable and is smoothed along, not across, the guide's edges. The normal equations
(diag(w) + λ L_I) t = diag(w) t̃ (L_I the guide-weighted graph Laplacian) are solved directly up to
MAX_DIRECT pixels. Larger maps are solved on a shrunken grid, upsampled, and refined on the full grid by
a few warm-started conjugate-gradient iterations (they remove the fine, edge-scale error first).
"""

from __future__ import annotations

import numpy as np

LAMBDA = 0.1
EPSILON = 1e-5
MAX_DIRECT = 150_000  # pixels solved with a sparse LU factorisation
CG_ITERATIONS = 60


def wls_smooth(
    values: np.ndarray,  # [H, W] map to smooth
    data_weight: np.ndarray,  # [H, W] reliability of each value, ≥ 0
    guide: np.ndarray,  # [H, W, C] image whose edges the result may follow
    lam: float = LAMBDA,
    eps: float = EPSILON,
    max_direct: int = MAX_DIRECT,
) -> np.ndarray:
    """The WLS solution [H, W] (module docstring)."""
    values = np.asarray(values, dtype=np.float64)
    h, w = values.shape
    assert data_weight.shape == (h, w), (data_weight.shape, values.shape)
    guide = np.asarray(guide, dtype=np.float64).reshape(h, w, -1)
    weight = np.asarray(data_weight, dtype=np.float64)
    # A floor keeps the system non-singular where no pixel of a smooth region is reliable.
    weight = np.maximum(weight / max(float(weight.max()), 1e-12), 1e-3)
    if h * w <= max_direct:
        return _solve_direct(values, weight, guide, lam, eps)

    import cv2

    scale = np.sqrt(max_direct / (h * w))
    size = (max(2, int(w * scale)), max(2, int(h * scale)))
    small = _solve_direct(
        cv2.resize(values, size, interpolation=cv2.INTER_AREA),
        cv2.resize(weight, size, interpolation=cv2.INTER_AREA),
        cv2.resize(guide, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], -1),
        lam,
        eps,
    )
    start = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return _refine_cg(start, values, weight, guide, lam, eps)


def _system(weight: np.ndarray, guide: np.ndarray, lam: float, eps: float):
    import scipy.sparse as sparse

    h, w = weight.shape
    index = np.arange(h * w).reshape(h, w)
    across = lam / (((guide[:, 1:] - guide[:, :-1]) ** 2).sum(-1) + eps)  # [H, W-1]
    down = lam / (((guide[1:] - guide[:-1]) ** 2).sum(-1) + eps)  # [H-1, W]
    rows = np.concatenate([index[:, :-1].ravel(), index[:-1].ravel()])
    cols = np.concatenate([index[:, 1:].ravel(), index[1:].ravel()])
    links = np.concatenate([across.ravel(), down.ravel()])
    n = h * w
    adjacency = sparse.coo_matrix((links, (rows, cols)), shape=(n, n)).tocsr()
    adjacency = adjacency + adjacency.T
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return (sparse.diags(degree + weight.ravel()) - adjacency).tocsc()


def _solve_direct(values, weight, guide, lam, eps) -> np.ndarray:
    from scipy.sparse.linalg import spsolve

    system = _system(weight, guide, lam, eps)
    return spsolve(system, (weight * values).ravel()).reshape(values.shape)


def _refine_cg(start, values, weight, guide, lam, eps) -> np.ndarray:
    import scipy.sparse as sparse
    from scipy.sparse.linalg import cg

    system = _system(weight, guide, lam, eps).tocsr()
    jacobi = sparse.diags(1.0 / system.diagonal())
    solution, _ = cg(system, (weight * values).ravel(), x0=start.ravel(), M=jacobi, maxiter=CG_ITERATIONS)
    return solution.reshape(values.shape)
