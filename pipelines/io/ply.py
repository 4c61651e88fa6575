"""Gaussian PLY files in the standard 3DGS layout (what the reference implementation and its viewers read).

Per vertex, float32 little-endian, in this order::

    x y z  nx ny nz  f_dc_0..2  f_rest_0..44  opacity  scale_0..2  rot_0..3

``opacity`` is a logit, ``scale_*`` are log standard deviations, ``rot_*`` a quaternion (w x y z), and the
SH coefficients are channel-major: f_rest_0..14 are the 15 higher-order coefficients of red, then green,
then blue (the reference code stores features_rest as [N, coeffs, 3] and transposes before flattening).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.atomic import atomic_path
from ..common.errors import UserError

SH_C0 = 0.28209479177387814  # Y_0^0 = 1 / (2 sqrt(pi))


def gaussian_attribute_names(sh_rest: int = 45) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(sh_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


@dataclass
class GaussianPly:
    """Raw (pre-activation) Gaussian parameters as stored on disk."""

    means: np.ndarray  # [N, 3]
    normals: np.ndarray  # [N, 3]
    sh_dc: np.ndarray  # [N, 3]
    sh_rest: np.ndarray  # [N, K, 3], K = (degree + 1)^2 - 1
    opacity_logits: np.ndarray  # [N]
    log_scales: np.ndarray  # [N, 3]
    quats: np.ndarray  # [N, 4] w x y z

    def __len__(self) -> int:
        return int(self.means.shape[0])


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    """Colour in [0, 1] → degree-0 SH coefficient (the 3DGS convention: colour = 0.5 + C0·f_dc)."""
    return (np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0


def sh_dc_to_rgb(sh_dc: np.ndarray) -> np.ndarray:
    return np.asarray(sh_dc, dtype=np.float64) * SH_C0 + 0.5


def encoded_colours(g: GaussianPly, encoding: str) -> GaussianPly:
    """``g`` with its colours taken from linear light to the files' ``encoding`` (SPEC §1a), for viewers that
    show SH colours as they are: the base colour c = 0.5 + C0·f_dc becomes encode(c), and the higher bands,
    which vary the colour around it with the view, are scaled by the curve's slope at c (the first-order
    change; exact for the base colour, for a view-independent Gaussian and for ``linear``)."""
    from .encoding import encode

    if encoding == "linear":
        return g
    base = sh_dc_to_rgb(g.sh_dc)
    step = 1e-4
    slope = (encode(base + step, encoding) - encode(np.maximum(base - step, 0.0), encoding)) / (
        base + step - np.maximum(base - step, 0.0))
    from dataclasses import replace

    return replace(g, sh_dc=rgb_to_sh_dc(encode(np.clip(base, 0.0, None), encoding)).astype(g.sh_dc.dtype),
                   sh_rest=(g.sh_rest * slope[:, None, :]).astype(g.sh_rest.dtype))


def write_gaussian_ply(path: Path, g: GaussianPly) -> Path:
    from plyfile import PlyData, PlyElement

    n = len(g)
    rest = np.asarray(g.sh_rest, dtype=np.float32).reshape(n, -1, 3)
    k = rest.shape[1]
    names = gaussian_attribute_names(3 * k)
    columns = [
        np.asarray(g.means, np.float32).reshape(n, 3),
        np.asarray(g.normals, np.float32).reshape(n, 3),
        np.asarray(g.sh_dc, np.float32).reshape(n, 3),
        rest.transpose(0, 2, 1).reshape(n, 3 * k),  # channel-major
        np.asarray(g.opacity_logits, np.float32).reshape(n, 1),
        np.asarray(g.log_scales, np.float32).reshape(n, 3),
        np.asarray(g.quats, np.float32).reshape(n, 4),
    ]
    flat = np.concatenate(columns, axis=1)
    if not np.isfinite(flat).all():
        raise ValueError("refusing to write non-finite Gaussian parameters")
    vertex = np.empty(n, dtype=[(name, "<f4") for name in names])
    for i, name in enumerate(names):
        vertex[name] = flat[:, i]
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    with atomic_path(Path(path)) as tmp:
        ply.write(str(tmp))
    return Path(path)


def write_point_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """A plain coloured point cloud: x y z (float32) and red green blue (uint8 from ``rgb`` in [0, 1]), the
    properties open3d and nerfstudio read as points and colours."""
    from plyfile import PlyData, PlyElement

    from .maps import to_uint8

    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    colours = to_uint8(np.asarray(rgb, np.float64).reshape(-1, 3))
    vertex = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, name in enumerate(("x", "y", "z")):
        vertex[name] = xyz[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = colours[:, i]
    with atomic_path(Path(path)) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(str(tmp))
    return Path(path)


def read_gaussian_ply(path: Path) -> GaussianPly:
    from plyfile import PlyData

    path = Path(path)
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"]
    except FileNotFoundError:
        raise UserError("file not found", path) from None
    except Exception as exc:
        raise UserError(f"not a readable PLY file ({exc})", path) from None
    props = [p.name for p in vertex.properties]
    required = [n for n in gaussian_attribute_names(0) if n not in ("nx", "ny", "nz")]  # normals optional
    missing = [name for name in required if name not in props]
    if missing:
        raise UserError(f"not a 3DGS Gaussian PLY: missing {', '.join(missing)}", path)
    n_rest = sum(1 for name in props if name.startswith("f_rest_"))
    if n_rest % 3 or int(round(np.sqrt(n_rest // 3 + 1))) ** 2 != n_rest // 3 + 1:
        raise UserError(f"{n_rest} f_rest_* attributes do not form whole SH bands", path)
    data = vertex.data

    def cols(names):
        return np.stack([np.asarray(data[name], dtype=np.float32) for name in names], axis=1)

    n = len(data)
    k = n_rest // 3
    rest = cols([f"f_rest_{i}" for i in range(n_rest)]) if n_rest else np.zeros((n, 0), np.float32)
    normals = cols(["nx", "ny", "nz"]) if "nx" in props else np.zeros((n, 3), np.float32)
    return GaussianPly(
        means=cols(["x", "y", "z"]),
        normals=normals,
        sh_dc=cols(["f_dc_0", "f_dc_1", "f_dc_2"]),
        sh_rest=rest.reshape(n, 3, k).transpose(0, 2, 1).copy(),
        opacity_logits=np.asarray(data["opacity"], dtype=np.float32),
        log_scales=cols(["scale_0", "scale_1", "scale_2"]),
        quats=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
    )
