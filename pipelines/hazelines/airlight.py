"""Airlight from haze-lines (after Berman, Treibitz & Avidan, ICCP 2017), vectorised.

Under I = J t + A (1 − t) the colours of pixels that share a clean colour J lie on a line through the
airlight A. Projected onto a plane of two colour channels the lines still meet at A's projection, so a
2-D Hough transform finds it. The image colours are clustered (colours.py, ~1000 clusters weighted by
their pixel fraction); for every candidate a on a grid and every line angle θ (N_ANGLES, 1° apart, over
the directions toward darker colours) the support V(a, θ) is the summed weight of the clusters darker
than a in both channels (the airlight is the brightest point of its haze-lines) that lie within
LINE_TOLERANCE of the line through a at angle θ. A plane scores a candidate by Σ_θ V(a, θ)²: clusters
that line up on few lines through a outweigh the same clusters scattered over many.

The three planes (RG, GB, RB) are combined by multiplying their normalised scores on the 3-D grid, and
the product by D(a)^DOMINANCE_POWER, D(a) the pixel fraction darker than a in all three channels: a
candidate inside the colour cloud sits at the end of many short texture lines and would otherwise win in
a light haze. Coarse grid (0.02), then a fine one (0.01) around the best cell.

Differences from the paper, chosen on synthetic scenes with known A: the paper counts a line when two
clusters lie on it and sums (1 + 5 e^{−r})-weighted votes; with ~1000 clusters nearly every line through
every candidate has two, so that score barely depends on collinearity (0.05-0.12 error on hand-built
haze, versus ≤ 0.02 with the squared support).
"""

from __future__ import annotations

import numpy as np

from .colours import cluster_colours

COARSE_SPACING = 0.02  # candidate airlight step per channel, first pass
GRID_SPACING = 0.01  # ... second pass, around the best coarse cell
A_MIN = (0.0, 0.05, 0.1)  # lowest candidate per channel (as in the paper)
N_ANGLES = 90  # line angles over the quarter of directions toward darker colours (1° apart)
LINE_TOLERANCE = 0.0025  # largest distance of a cluster from a line it votes for
DOMINANCE_POWER = 6  # exponent of the fraction of pixels darker than the candidate
N_CLUSTERS = 1000
MAX_SIDE = 480  # images are shrunk to this longest side before clustering
PLANES = ((0, 1), (1, 2), (0, 2))  # RG, GB, RB


def haze_line_airlight(image: np.ndarray) -> np.ndarray:
    """Airlight [3] in [0, 1] of a foggy image [H, W, 3] (float in [0, 1]): the Hough vote of this module on
    its clustered colours (``restore.estimate_airlight`` chooses between this and water's veiling light)."""
    image = check_image(image)
    clusters = cluster_colours(shrink(image).reshape(-1, 3), N_CLUSTERS)
    return hough_airlight(clusters.centres, clusters.weights)


def hough_airlight(
    colours: np.ndarray,  # [K, 3] cluster colours
    weights: np.ndarray,  # [K] pixel fraction of each cluster
    a_min: tuple[float, float, float] = A_MIN,
    a_max: float = 1.0,
) -> np.ndarray:
    """The airlight [3] where the haze-lines of the three channel-pair planes meet best (module docstring).

    A coarse grid (COARSE_SPACING) over the whole range, then a fine one (GRID_SPACING) around its best
    cell.
    """
    colours = np.asarray(colours, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    lo = np.asarray(a_min, dtype=np.float64)
    grids = [np.arange(lo[c], a_max + 1e-9, COARSE_SPACING) for c in range(3)]
    best, score = _best_on_grid(colours, weights, grids)
    if score <= 0:  # nothing votes (e.g. a flat image): the brightest colour
        return np.clip(colours[np.argmax(colours.sum(1))], 0.0, 1.0)
    half = COARSE_SPACING
    grids = [np.arange(max(lo[c], best[c] - half), min(a_max, best[c] + half) + 1e-9, GRID_SPACING) for c in range(3)]
    fine, fine_score = _best_on_grid(colours, weights, grids)
    return np.clip(fine if fine_score > 0 else best, 0.0, 1.0)


def _best_on_grid(colours, weights, grids) -> tuple[np.ndarray, float]:
    scores = {}
    for i, j in PLANES:
        scores[i, j] = plane_scores(colours[:, [i, j]], weights, grids[i], grids[j])
    rg, gb, rb = (scores[p] / max(scores[p].max(), 1e-300) for p in PLANES)
    total = rg[:, :, None] * gb[None, :, :] * rb[:, None, :]  # [R, G, B]
    total = total * dominated_fraction(colours, weights, grids) ** DOMINANCE_POWER
    r, g, b = np.unravel_index(np.argmax(total), total.shape)
    return np.array([grids[0][r], grids[1][g], grids[2][b]]), float(total[r, g, b])


def dominated_fraction(colours: np.ndarray, weights: np.ndarray, grids: list[np.ndarray]) -> np.ndarray:
    """[R, G, B]: the weight of the clusters darker than each grid candidate in all three channels."""
    idx = [np.searchsorted(grids[c], colours[:, c], side="right") for c in range(3)]  # first cell above
    keep = np.all([idx[c] < len(grids[c]) for c in range(3)], axis=0)
    hist = np.zeros([len(g) for g in grids])
    np.add.at(hist, (idx[0][keep], idx[1][keep], idx[2][keep]), weights[keep])
    return hist.cumsum(0).cumsum(1).cumsum(2)


def plane_scores(
    points: np.ndarray,  # [K, 2] cluster colours in one channel pair
    weights: np.ndarray,  # [K] pixel fraction of each cluster
    grid_x: np.ndarray,  # [X] candidate airlight values, first channel
    grid_y: np.ndarray,  # [Y] ... second channel
    n_angles: int = N_ANGLES,
    tolerance: float = LINE_TOLERANCE,
) -> np.ndarray:
    """Hough score [X, Y] of every candidate airlight in one channel-pair plane (module docstring)."""
    cand = np.stack(np.meshgrid(grid_x, grid_y, indexing="ij"), axis=-1).reshape(-1, 2)  # [M, 2]
    points = points.astype(np.float32)  # single precision: half the memory traffic, ample for 0.0025
    dx = cand[:, None, 0].astype(np.float32) - points[None, :, 0]  # [M, K], > 0 where the candidate is brighter
    dy = cand[:, None, 1].astype(np.float32) - points[None, :, 1]
    m_idx, k_idx = np.nonzero((dx > 0) & (dy > 0))  # the brightness constraint
    dx, dy = dx[m_idx, k_idx], dy[m_idx, k_idx]
    radius = np.hypot(dx, dy)
    angle = np.arctan2(dy, dx)  # in (0, π/2): the cluster lies down-left of the candidate
    step = np.float32((np.pi / 2) / n_angles)
    # Lines θ_j = (j + 1/2)·step through the candidate pass within `tolerance` of the cluster for
    # |θ_j − angle| < asin(tolerance / radius): a run of angle bins [first, last].
    half = np.arcsin(np.minimum(np.float32(1.0), np.float32(tolerance) / np.maximum(radius, np.float32(1e-12))))
    first = np.clip(np.ceil((angle - half) / step - 0.5), 0, n_angles - 1).astype(np.int64)
    last = np.clip(np.floor((angle + half) / step - 0.5), 0, n_angles - 1).astype(np.int64)
    hit = last >= first
    m_idx, k_idx, first, last = m_idx[hit], k_idx[hit], first[hit], last[hit]
    vote = weights[k_idx]
    width = n_angles + 1
    # support[m, j] = Σ of the weights of the clusters on line j of candidate m (a difference array)
    size = len(cand) * width
    diff = np.bincount(m_idx * width + first, weights=vote, minlength=size)
    diff -= np.bincount(m_idx * width + last + 1, weights=vote, minlength=size)
    support = np.cumsum(diff.reshape(len(cand), width), axis=1)[:, :n_angles]
    return (support**2).sum(axis=1).reshape(len(grid_x), len(grid_y))


def shrink(image: np.ndarray, max_side: int = MAX_SIDE) -> np.ndarray:
    """The image scaled down (area averaging) so that its longest side is at most ``max_side``."""
    h, w = image.shape[:2]
    if max(h, w) <= max_side:
        return image
    import cv2

    scale = max_side / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image.astype(np.float32), size, interpolation=cv2.INTER_AREA).astype(image.dtype)


def check_image(image: np.ndarray) -> np.ndarray:
    """A float image [H, W, 3] as float64 clipped to [0, 1] (an AssertionError for anything else)."""
    image = np.asarray(image)
    assert image.ndim == 3 and image.shape[2] == 3, f"expected an [H, W, 3] image, got {image.shape}"
    assert np.issubdtype(image.dtype, np.floating), f"expected a float image in [0, 1], got {image.dtype}"
    return np.clip(image.astype(np.float64), 0.0, 1.0)
