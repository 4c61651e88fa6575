"""Rotation matrices of quaternions (w, x, y, z), the one definition the rasterizer's twin, density control
and the medium's microflakes share."""

from __future__ import annotations

import torch
from torch import Tensor

QUAT_EPS = 1e-12  # normalising a zero quaternion gives zero (identity rotation), not NaN


def rotmat_from_unit(q: Tensor) -> Tensor:  # [..., 4] unit (w, x, y, z) -> [..., 3, 3]
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def quat_to_rotmat(quats: Tensor) -> Tensor:  # [..., 4] (w, x, y, z), any norm -> [..., 3, 3]
    """R of q / max(|q|, QUAT_EPS)."""
    return rotmat_from_unit(quats / quats.norm(dim=-1, keepdim=True).clamp_min(QUAT_EPS))
