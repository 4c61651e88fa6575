"""Colour clustering shared by the airlight and transmission estimators.

A uniform grid over the image's own colour range gives the initial clusters (no random seed), and a
few Lloyd (k-means) iterations move each centre to the mean of its pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ColourClusters:
    centres: np.ndarray  # [K, 3] mean colour of each cluster
    weights: np.ndarray  # [K] fraction of the pixels in each cluster (sums to 1)
    labels: np.ndarray  # [N] cluster index of each pixel


def cluster_colours(pixels: np.ndarray, n_clusters: int = 1000, iterations: int = 3) -> ColourClusters:
    """At most ``n_clusters`` colour clusters of ``pixels`` [N, 3]; deterministic."""
    from scipy.spatial import cKDTree

    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 3)
    assert len(pixels) > 0, "no pixels to cluster"
    lo = pixels.min(axis=0)
    span = np.maximum(pixels.max(axis=0) - lo, 1e-6)
    labels = np.zeros(len(pixels), dtype=np.int64)
    # The finest grid whose occupied cells stay within the budget.
    for levels in range(2, 257):
        cells = np.minimum(((pixels - lo) / span * levels).astype(np.int64), levels - 1)
        codes = (cells[:, 0] * levels + cells[:, 1]) * levels + cells[:, 2]
        unique, inverse = np.unique(codes, return_inverse=True)
        if len(unique) > n_clusters:
            break
        labels = inverse.reshape(-1)
    centres = _means(pixels, labels)
    for _ in range(iterations):
        labels = cKDTree(centres).query(pixels)[1]
        centres = _means(pixels, labels)
        labels = np.unique(labels, return_inverse=True)[1].reshape(-1)  # drop clusters left empty
    counts = np.bincount(labels).astype(np.float64)
    return ColourClusters(centres=_means(pixels, labels), weights=counts / counts.sum(), labels=labels)


def _means(pixels: np.ndarray, labels: np.ndarray) -> np.ndarray:
    counts = np.bincount(labels)
    keep = counts > 0
    sums = np.stack([np.bincount(labels, weights=pixels[:, c], minlength=len(counts)) for c in range(3)], axis=1)
    return sums[keep] / counts[keep, None]
