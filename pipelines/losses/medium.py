"""Priors on the medium branch, as pure functions of tensors."""

from __future__ import annotations

from torch import Tensor


def total_variation(grid: Tensor) -> Tensor:  # [X, Y, Z, C] -> []
    """Squared-difference total variation (Plenoxels' smoothness prior) of a channels-last grid:

        TV = mean (g[i+1, j, k] − g[i, j, k])² + mean (g[i, j+1, k] − g[i, j, k])² + mean (g[i, j, k+1] − g[i, j, k])²

    each mean over channels and the node pairs along that axis.
    """
    if grid.dim() != 4:
        raise ValueError(f"grid must be [X, Y, Z, C], got {list(grid.shape)}")
    g = grid
    return ((g[1:] - g[:-1]) ** 2).mean() + ((g[:, 1:] - g[:, :-1]) ** 2).mean() \
        + ((g[:, :, 1:] - g[:, :, :-1]) ** 2).mean()
