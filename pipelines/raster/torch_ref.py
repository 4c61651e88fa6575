"""Plain-torch twin of the 3DGS rasterizer: the readable, slow, autograd-differentiable reference.

Every fast backend (native CPU, CUDA) is tested against this file; it fixes the maths:

Projection (per Gaussian, camera-space mean t = R x + t_cam, depth z = t_z):
    cull if z < near or z > far
    mean2d   = (fx t_x / z + cx,  fy t_y / z + cy)
    J        = [[fx/z, 0, -fx t'_x / z^2], [0, fy/z, -fy t'_y / z^2]],
               t'_x = z * clamp(t_x / z, -(cx/fx + 0.3 tan_x), (W - cx)/fx + 0.3 tan_x), tan_x = W / (2 fx)
               (likewise y): x/z is clamped to 1.3x the field of view, as in 3DGS / gsplat
    Sigma    = R(q) S S^T R(q)^T,  S = diag(scales),  q normalised (w, x, y, z)
    cov2d    = J R_cam Sigma R_cam^T J^T + 0.3 I          (dilation, no opacity compensation)
    conic    = cov2d^-1 = (c, -b, a) / det  for cov2d = [[a, b], [b, c]];  cull if det <= 0
    radius   = ceil(3 sqrt(lambda_max(cov2d)));  cull if the box mean2d +- radius misses the image

Binning: a Gaussian goes to every tile (tile_size^2 pixels) that its box overlaps,
    tiles x in [floor((mx - r)/ts), ceil((mx + r)/ts)) clamped to the grid (likewise y),
    and within a tile Gaussians are in increasing depth (ties by index).

Compositing (per pixel centre p = (x + 0.5, y + 0.5), front to back over its tile's list):
    d = p - mean2d,  power = -1/2 (conic_a d_x^2 + conic_c d_y^2) - conic_b d_x d_y
    skip if power > 0;  alpha = min(0.99, opacity exp(power));  skip if alpha < 1/255
    T_next = T (1 - alpha);  stop (excluding this Gaussian) if T_next < 1e-4
    colour += T alpha c,  depth += T alpha z,  T = T_next
    raw outputs: colour, depth (not normalised), alpha = 1 - T_final
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..common.rotations import quat_to_rotmat

# The constants of the maths above; csrc/rasterize.h repeats them and must stay in step.
EPS2D = 0.3  # px^2 added to the 2-D covariance diagonal
FOV_CLAMP_MARGIN = 0.3  # x/z is clamped to (1 + margin) times the half field of view
ALPHA_MIN = 1.0 / 255.0  # contributions below this are skipped
ALPHA_MAX = 0.99  # alpha is clamped so that 1 - alpha never vanishes
TRANSMITTANCE_MIN = 1e-4  # a pixel stops once its transmittance would drop below this


@dataclass(frozen=True)
class Projection:
    means2d: Tensor  # [N, 2] pixel centres of the projected means (0 for culled Gaussians)
    conics: Tensor  # [N, 3] (a, b, c) of the inverse 2-D covariance [[a, b], [b, c]]
    depths: Tensor  # [N] camera-space z
    radii: Tensor  # [N] int32, 0 for culled Gaussians


def project(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    viewmat: Tensor,  # [4, 4]
    intrinsics: tuple[float, float, float, float],  # fx, fy, cx, cy
    width: int,
    height: int,
    near: float,
    far: float,
) -> Projection:
    fx, fy, cx, cy = intrinsics
    rot_cam = viewmat[:3, :3].to(means.dtype)
    t_cam = viewmat[:3, 3].to(means.dtype)
    mean_cam = means @ rot_cam.T + t_cam
    x, y, z = mean_cam.unbind(-1)
    in_depth = (z >= near) & (z <= far)
    # culled Gaussians get a harmless z so that no inf/NaN reaches autograd
    zs = torch.where(in_depth, z, torch.ones_like(z))

    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + FOV_CLAMP_MARGIN * tan_x
    lim_x_neg = cx / fx + FOV_CLAMP_MARGIN * tan_x
    lim_y_pos = (height - cy) / fy + FOV_CLAMP_MARGIN * tan_y
    lim_y_neg = cy / fy + FOV_CLAMP_MARGIN * tan_y
    u, v = x / zs, y / zs
    tx = zs * u.clamp(-lim_x_neg, lim_x_pos)
    ty = zs * v.clamp(-lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(zs)
    jac = torch.stack(
        [fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)], dim=-1
    ).reshape(-1, 2, 3)

    rot = quat_to_rotmat(quats)
    m = rot * scales[:, None, :]  # R S
    cov_world = m @ m.transpose(1, 2)
    cov_cam = rot_cam @ cov_world @ rot_cam.T
    cov2d = jac @ cov_cam @ jac.transpose(1, 2)
    a = cov2d[:, 0, 0] + EPS2D
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + EPS2D
    det = a * c - b * b
    ok_det = det > 0
    det_s = torch.where(ok_det, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], dim=-1)

    half_trace = 0.5 * (a + c)
    lam_max = half_trace + torch.sqrt((half_trace * half_trace - det).clamp_min(0.0))
    radius = torch.ceil(3.0 * torch.sqrt(lam_max.detach().clamp_min(0.0)))
    mean2d = torch.stack([fx * u + cx, fy * v + cy], dim=-1)
    mx, my = mean2d.detach().unbind(-1)
    on_image = (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
    visible = in_depth & ok_det & on_image
    radii = torch.where(visible, radius, torch.zeros_like(radius)).to(torch.int32)
    mean2d = torch.where(visible[:, None], mean2d, torch.zeros_like(mean2d))
    return Projection(means2d=mean2d, conics=conics, depths=z, radii=radii)


def tile_rects(means2d: Tensor, radii: Tensor, tile_size: int, tiles_x: int, tiles_y: int) -> Tensor:
    """[N, 4] int64 (x0, x1, y0, y1), half-open tile ranges covered by each box mean2d +- radius."""
    m = means2d.detach()
    r = radii.to(m.dtype)
    x0 = torch.floor((m[:, 0] - r) / tile_size).clamp(0, tiles_x)
    x1 = torch.ceil((m[:, 0] + r) / tile_size).clamp(0, tiles_x)
    y0 = torch.floor((m[:, 1] - r) / tile_size).clamp(0, tiles_y)
    y1 = torch.ceil((m[:, 1] + r) / tile_size).clamp(0, tiles_y)
    rects = torch.stack([x0, x1, y0, y1], dim=-1).long()
    return torch.where((radii > 0)[:, None], rects, torch.zeros_like(rects))


def bin_gaussians(
    means2d: Tensor, depths: Tensor, radii: Tensor, tile_size: int, tiles_x: int, tiles_y: int
) -> tuple[Tensor, Tensor]:
    """Tile lists: (gaussian ids sorted by tile then depth [M], tile offsets [tiles + 1])."""
    rects = tile_rects(means2d, radii, tile_size, tiles_x, tiles_y)
    visible = torch.nonzero(radii > 0).flatten()
    order = visible[torch.sort(depths.detach()[visible], stable=True).indices]
    x0, x1, y0, y1 = rects[order].unbind(-1)
    span_x = x1 - x0
    counts = span_x * (y1 - y0)
    num_tiles = tiles_x * tiles_y
    if int(counts.sum()) == 0:
        return order.new_zeros(0), order.new_zeros(num_tiles + 1)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(order.numel()).repeat_interleave(counts)
    k = torch.arange(int(counts.sum())) - starts[rank]
    tile_id = (y0[rank] + k // span_x[rank]) * tiles_x + x0[rank] + k % span_x[rank]
    key = tile_id * order.numel() + rank  # tile major, depth rank minor
    perm = torch.sort(key).indices
    ids = order[rank[perm]]
    offsets = torch.zeros(num_tiles + 1, dtype=torch.long)
    offsets[1:] = torch.cumsum(torch.bincount(tile_id, minlength=num_tiles), 0)
    return ids, offsets


def composite_tiles(
    proj: Projection,
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, C]
    width: int,
    height: int,
    tile_size: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Raw outputs (colour [H, W, C], depth [H, W] not normalised, alpha [H, W]), one tile at a time."""
    ts = tile_size
    tiles_x, tiles_y = math.ceil(width / ts), math.ceil(height / ts)
    ids, offsets = bin_gaussians(proj.means2d, proj.depths, proj.radii, ts, tiles_x, tiles_y)
    num_channels = colors.shape[1]
    dtype = colors.dtype
    lane = torch.arange(ts, dtype=dtype) + 0.5
    tile_colors, tile_depths, tile_trans = [], [], []
    for tile in range(tiles_x * tiles_y):
        ty, tx = divmod(tile, tiles_x)
        g = ids[offsets[tile] : offsets[tile + 1]]
        if g.numel() == 0:
            tile_colors.append(colors.new_zeros(ts * ts, num_channels))
            tile_depths.append(colors.new_zeros(ts * ts))
            tile_trans.append(colors.new_ones(ts * ts))
            continue
        px = (tx * ts + lane).repeat(ts)  # row-major pixels of the tile
        py = (ty * ts + lane).repeat_interleave(ts)
        dx = px[:, None] - proj.means2d[g, 0][None, :]  # [P, n]
        dy = py[:, None] - proj.means2d[g, 1][None, :]
        ca, cb, cc = (proj.conics[g, i][None, :] for i in range(3))
        power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
        alpha = (opacities[g][None, :] * torch.exp(power)).clamp(max=ALPHA_MAX)
        valid = (power <= 0) & (alpha >= ALPHA_MIN)
        alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
        with torch.no_grad():  # the 3DGS stop rule: drop the Gaussian that would push T below T_min
            included = torch.cumprod(1 - alpha, dim=1) >= TRANSMITTANCE_MIN
        alpha = torch.where(included, alpha, torch.zeros_like(alpha))
        trans_after = torch.cumprod(1 - alpha, dim=1)
        trans_before = torch.cat([torch.ones_like(trans_after[:, :1]), trans_after[:, :-1]], dim=1)
        weight = alpha * trans_before
        tile_colors.append(weight @ colors[g])
        tile_depths.append(weight @ proj.depths[g])
        tile_trans.append(trans_after[:, -1])

    def untile(parts: list[Tensor]) -> Tensor:
        img = torch.stack(parts).reshape(tiles_y, tiles_x, ts, ts, -1).permute(0, 2, 1, 3, 4)
        return img.reshape(tiles_y * ts, tiles_x * ts, -1)[:height, :width]

    color = untile(tile_colors)
    depth = untile(tile_depths)[..., 0]
    alpha_out = 1 - untile(tile_trans)[..., 0]
    return color, depth, alpha_out
