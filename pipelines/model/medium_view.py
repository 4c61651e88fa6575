"""The medium as one view sees it: τ and S for every Gaussian, and A_∞ for rays that hit nothing.

Two evaluations of the same integrals (`medium.MediumField.integrate`):

- ``ExactMedium``: K midpoint samples from the camera centre to each Gaussian's mean; N·K field lookups.
- ``FrustumMedium``: the integrals on a coarse per-view frustum grid — G_u × G_v rays through a regular
  lattice of pixel positions (the image plus a margin), each with K + 1 nodes at distances spaced
  uniformly in w = t / (t + t_½) up to the far bound (t_½ = distance from the camera to the box centre:
  fine steps near the scene, long ones far away). A Gaussian reads τ and S by trilinear interpolation
  at (its pixel, w(its distance)). The cost is G_u·G_v·K lookups plus one interpolation per Gaussian:
  independent of the number of Gaussians. The medium is low-frequency, so the lattice can be coarse.

Both give A_∞ = S(far) + τ_B(far) · bg and the transmission of the far bound τ_D(far) per pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..raster import Camera
from ..scene.rays import pixel_directions
from . import medium_native
from .medium import MediumField, RayIntegrals, trilinear


@dataclass(frozen=True)
class GaussianMedium:
    """Per-Gaussian medium terms for one view."""

    trans_direct: Tensor  # [N, 3] τ_D,i
    scatter: Tensor  # [N, 3] (1 − τ_B,i) A_i


def pixel_rays(camera: Camera, u: Tensor, v: Tensor) -> Tensor:  # u, v [...] pixel coords -> [..., 3] unit dirs
    """Unit world directions of the rays through pixel positions (u, v) (pixel centres at +0.5)."""
    world = pixel_directions(camera, u, v)
    return world / world.norm(dim=-1, keepdim=True)


class ExactMedium:
    """K-sample quadrature from the camera centre to every Gaussian (and to the far bound per pixel)."""

    def __init__(self, field: MediumField, camera: Camera, far: float, samples: int, background_cell_px: int = 8):
        self.field, self.camera, self.far, self.samples = field, camera, float(far), int(samples)
        self.center = camera.center.to(field.params["grid"].dtype)
        self.background_cell_px = background_cell_px

    def lookup(self, means: Tensor) -> GaussianMedium:  # [N, 3]
        """Positions enter as constants, as in ``FrustumMedium.lookup``."""
        offset = means.detach().to(self.center.dtype) - self.center
        dist = offset.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        dirs = offset / dist
        fractions = torch.linspace(0, 1, self.samples + 1, dtype=dist.dtype, device=dist.device)
        integrals = self.field.integrate(self.center.expand_as(dirs), dirs, dist.clamp_max(self.far) * fractions)
        return GaussianMedium(trans_direct=integrals.trans_direct[:, -1], scatter=integrals.scatter[:, -1])

    def background(self) -> tuple[Tensor, Tensor]:  # ([H, W, 3] A_∞, [H, W, 3] τ_D(far))
        """Per pixel, through a lattice of rays every ``background_cell_px`` pixels, bilinearly upsampled."""
        return _background_from_lattice(self.field, self.camera, self.far, self.samples, self.background_cell_px)


class FrustumMedium:
    """The integrals on a coarse frustum lattice of the view, looked up per Gaussian (module docstring)."""

    def __init__(self, field: MediumField, camera: Camera, far: float, samples: int, cell_px: float = 16.0,
                 max_rays: int = 32, margin: float = 0.1):
        self.field, self.camera = field, camera
        dtype = field.params["grid"].dtype
        self.center = camera.center.to(dtype)
        self.far = float(far)
        w, h = int(camera.width), int(camera.height)
        self.u_range = (-margin * w, (1 + margin) * w)
        self.v_range = (-margin * h, (1 + margin) * h)
        span_u, span_v = self.u_range[1] - self.u_range[0], self.v_range[1] - self.v_range[0]
        self.num_u = int(min(max_rays, max(4, math.ceil(span_u / cell_px) + 1)))
        self.num_v = int(min(max_rays, max(4, math.ceil(span_v / cell_px) + 1)))
        device = self.center.device
        u = torch.linspace(*self.u_range, self.num_u, dtype=dtype, device=device)
        v = torch.linspace(*self.v_range, self.num_v, dtype=dtype, device=device)
        vv, uu = torch.meshgrid(v, u, indexing="ij")  # [Gv, Gu]
        dirs = pixel_rays(camera, uu, vv).reshape(-1, 3)
        box_center = field.box_center.to(dtype)
        self.t_half = float((box_center - self.center).norm().clamp_min(1e-3))
        self.w_far = self.far / (self.far + self.t_half)
        w_nodes = torch.linspace(0, self.w_far, samples + 1, dtype=dtype, device=device)
        t_nodes = self.t_half * w_nodes / (1 - w_nodes)
        integrals = field.integrate(self.center.expand_as(dirs), dirs, t_nodes.expand(dirs.shape[0], -1))
        gv, gu, k1 = self.num_v, self.num_u, samples + 1
        # [Gv, Gu, K+1, 6]: (τ_D, S) at every lattice node, axes (v, u, w)
        self.volume = torch.cat([integrals.trans_direct, integrals.scatter], dim=-1).view(gv, gu, k1, 6)
        self.far_lattice = _far_values(field, integrals).view(gv, gu, 6)

    def lookup(self, means: Tensor) -> GaussianMedium:  # [N, 3]
        """Trilinear read at each Gaussian's (v, u, w). The Gaussians' positions enter as constants: their
        gradients come from the rasterizer, the medium's from the values it is read at."""
        return self.read(self.lattice_coords(means))

    @torch.no_grad()
    def lattice_coords(self, points: Tensor) -> Tensor:  # [N, 3] world -> [N, 3] in [-1, 1]
        """Where points sit in the lattice, (v, u, w) normalised. It depends only on the camera, the scene
        box and the options, so fixed points (SfM anchors) can keep theirs for the whole run."""
        cam = self.camera
        dtype = self.volume.dtype
        points = points.detach().to(dtype)
        local = points @ cam.viewmat[:3, :3].to(dtype).T + cam.viewmat[:3, 3].to(dtype)
        fx, fy, cx, cy = cam.intrinsics
        z = local[:, 2].clamp_min(1e-6)  # Gaussians behind the camera are culled by the rasterizer anyway
        u = fx * local[:, 0] / z + cx
        v = fy * local[:, 1] / z + cy
        dist = (points - self.center).norm(dim=-1)
        w = dist / (dist + self.t_half)
        return torch.stack([_normalised(v, *self.v_range), _normalised(u, *self.u_range),
                            (2 * w / self.w_far - 1).clamp(-1, 1)], dim=-1)

    def read(self, coords: Tensor) -> GaussianMedium:  # [N, 3] from ``lattice_coords``
        interpolate = medium_native.trilinear if self.field.native() else trilinear
        values = interpolate(self.volume, coords)  # [N, 6]
        return GaussianMedium(trans_direct=values[:, 0:3], scatter=values[:, 3:6])

    def background(self) -> tuple[Tensor, Tensor]:  # ([H, W, 3] A_∞, [H, W, 3] τ_D(far))
        return _upsample_lattice(self.far_lattice, self.camera, self.u_range, self.v_range)


def _far_values(field: MediumField, integrals: RayIntegrals) -> Tensor:  # [R, 6]
    """(A_∞, τ_D(far)) per ray: A_∞ = S(far) + τ_B(far) · bg."""
    return torch.cat([integrals.scatter[:, -1] + integrals.trans_back[:, -1] * field.background,
                      integrals.trans_direct[:, -1]], dim=-1)


def _normalised(value: Tensor, lo: float, hi: float) -> Tensor:
    return (2 * (value - lo) / (hi - lo) - 1).clamp(-1, 1)


def _interpolation_matrix(num_pixels: int, lo: float, hi: float, num_nodes: int, dtype, device) -> Tensor:
    """[num_pixels, num_nodes] linear-interpolation weights at pixel centres of nodes spanning [lo, hi]."""
    pos = ((torch.arange(num_pixels, dtype=dtype, device=device) + 0.5 - lo) / (hi - lo) * (num_nodes - 1))
    pos = pos.clamp(0, num_nodes - 1)
    base = pos.floor().clamp(max=num_nodes - 2).long()
    frac = pos - base.to(dtype)
    weights = torch.zeros(num_pixels, num_nodes, dtype=dtype, device=device)
    rows = torch.arange(num_pixels, device=device)
    weights[rows, base] = 1 - frac
    weights[rows, base + 1] += frac
    return weights


def _upsample_lattice(lattice: Tensor, camera: Camera, u_range, v_range) -> tuple[Tensor, Tensor]:
    """Bilinear interpolation of a [Gv, Gu, 6] lattice (spanning u_range × v_range) at the pixel centres,
    as two small matrix products (separable weights)."""
    h, w = int(camera.height), int(camera.width)
    gv, gu, channels = lattice.shape
    rows = _interpolation_matrix(h, *v_range, gv, lattice.dtype, lattice.device)  # [H, Gv]
    cols = _interpolation_matrix(w, *u_range, gu, lattice.dtype, lattice.device)  # [W, Gu]
    values = torch.einsum("hv,vuc,wu->hwc", rows, lattice, cols)  # [H, W, 6]
    return values[..., 0:3], values[..., 3:6]


def _background_from_lattice(field: MediumField, camera: Camera, far: float, samples: int,
                             cell_px: float) -> tuple[Tensor, Tensor]:
    """A_∞ and τ_D(far) on rays every ``cell_px`` pixels with K samples uniform in distance, upsampled."""
    dtype = field.params["grid"].dtype
    center = camera.center.to(dtype)
    w, h = int(camera.width), int(camera.height)
    num_u, num_v = max(2, math.ceil(w / cell_px) + 1), max(2, math.ceil(h / cell_px) + 1)
    u = torch.linspace(0, w, num_u, dtype=dtype, device=center.device)
    v = torch.linspace(0, h, num_v, dtype=dtype, device=center.device)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    dirs = pixel_rays(camera, uu, vv).reshape(-1, 3)
    t_nodes = torch.linspace(0, far, samples + 1, dtype=dtype, device=center.device)
    integrals = field.integrate(center.expand_as(dirs), dirs, t_nodes.expand(dirs.shape[0], -1))
    return _upsample_lattice(_far_values(field, integrals).view(num_v, num_u, 6), camera, (0.0, float(w)),
                             (0.0, float(h)))


EVALUATIONS = {"frustum": FrustumMedium, "gaussian": ExactMedium}
