"""`--model nerf`: the NeRF baseline of the paper's comparison (Mildenhall et al. 2020), in clear air.

A radiance field (σ, c) = F(γ(x), γ(d)) of MLPs, rendered by quadrature along camera rays:

    γ(p) = (p, sin(2⁰πp), cos(2⁰πp), …, sin(2^{L−1}πp), cos(2^{L−1}πp))   per coordinate, L = 10 for the
           position (normalised to the scene's bounding sphere), L = 4 for the unit view direction
    F: ``depth`` ReLU layers of ``width`` with γ(x) concatenated again after layer ``depth // 2``; σ = softplus
       of a linear head on the last layer (the paper: ReLU; see `RadianceMLP`); c = sigmoid of a width/2 layer on (feature, γ(d))
    Ĉ(r) = Σ_i T_i α_i c_i + T_N · bg,   α_i = 1 − exp(−σ_i δ_i ‖d‖),   T_i = Π_{j<i} (1 − α_j)

with t the camera z-depth of the sample (rays have camera z = 1, `pipelines.scene.rays`) and δ_i = t_{i+1}
− t_i, the last interval ending at the ray's far bound. bg is a learned constant colour, the same
background term the 3DGS row has (so neither baseline has to grow geometry for the sky). Hierarchical
sampling: ``samples`` stratified samples of the coarse MLP between near and far; ``fine_samples`` more
drawn by inverse transform from the piecewise-constant pdf of the coarse weights; the fine MLP evaluates
all of them (sorted). Loss (NeRF's): ‖Ĉ_c − C‖² + ‖Ĉ_f − C‖², the coarse term logged as ``loss_coarse``.
Renders use the fine network and deterministic samples (bin midpoints, the pdf at evenly spaced u).

Near and far of a camera come from the seed points (the SfM cloud) it sees: ``near_scale`` × their 1 %
depth and ``far_scale`` × their 99 % depth. Depth is Σ w_i t_i / Σ w_i where Σ w_i > 0 (0 elsewhere), the
rasterizer's definition; alpha is Σ w_i. The medium is not modelled (clear air: clean = rgb, τ = 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..io.ply import GaussianPly
from ..raster import Camera
from ..scene.rays import image_pixels, pixel_rays
from ..scene.views import camera_from_view
from .base import ModelHooks, ModelOptions, ModelSpec, RayRender, Render, option

_EPS_WEIGHT = 1e-5  # Σ w below this: the ray hit nothing (depth 0), as the rasterizer's alpha threshold


@dataclass(frozen=True)
class NerfOptions(ModelOptions):
    """Options of `--model nerf` (recorded in the train manifest). The defaults are the paper's; a CPU run
    without them given takes `CPU_DEFAULTS` (train's device budget)."""

    width: int = option(256, "--nerf-width", "MLP width.")
    depth: int = option(8, "--nerf-depth", "MLP layers.")
    pos_freqs: int = 10
    dir_freqs: int = 4
    samples: int = option(64, "--nerf-samples", "Coarse samples per ray.")
    fine_samples: int = option(128, "--nerf-fine-samples", "Importance samples per ray, 0 for no fine network.")
    ray_batch: int = option(4096, "--ray-batch", "Rays per step.")
    chunk: int = 16384  # rays per forward pass when rendering a whole image (bounds memory)
    lr: float = 5e-4
    lr_final: float = 5e-5  # exponential decay to this over the run
    near_scale: float = 0.8
    far_scale: float = 1.25

    def check(self) -> None:
        for name in ("width", "depth", "samples", "ray_batch", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"nerf {name} must be at least 1, got {getattr(self, name)}")
        for name in ("pos_freqs", "dir_freqs", "fine_samples"):
            if getattr(self, name) < 0:
                raise ValueError(f"nerf {name} must be ≥ 0, got {getattr(self, name)}")
        if not (0 < self.near_scale <= 1 <= self.far_scale):
            raise ValueError(f"nerf bounds need 0 < near_scale ≤ 1 ≤ far_scale, got {self.near_scale}, {self.far_scale}")
        if not (self.lr > 0 and self.lr_final > 0):
            raise ValueError("nerf learning rates must be positive")


# Without CUDA: a narrower, shallower network, fewer samples and rays, 1/17 of the paper's multiply-adds per
# ray. Same maths, smaller numbers; still 0.7 s a step on the fog sample on 2 cores (docs/commands.md, `--model nerf`).
CPU_DEFAULTS = NerfOptions(width=128, depth=4, samples=32, fine_samples=32, ray_batch=512)


def nerf_defaults(device_type: str) -> NerfOptions:
    return NerfOptions() if device_type == "cuda" else CPU_DEFAULTS


def positional_encoding(x: Tensor, freqs: int) -> Tensor:  # [..., C] -> [..., C (1 + 2 freqs)]
    """γ(x): x itself, then sin and cos of 2^k π x for k = 0 .. freqs − 1 (grouped by frequency)."""
    if freqs == 0:
        return x
    scales = (2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)) * math.pi
    angles = (x[..., None, :] * scales[:, None]).flatten(-2)  # [..., freqs · C]
    return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=-1)


class RadianceMLP(nn.Module):
    """NeRF's MLP: (γ(x), γ(d)) -> (σ > 0 [...], rgb in (0, 1) [..., 3]). σ is a softplus of its head, as
    nerfstudio's vanilla NeRF has it: with the paper's ReLU, a network whose density head starts negative
    everywhere never learns (it happened here to the coarse network on the fog sample: zero weights, no
    gradient)."""

    def __init__(self, width: int, depth: int, pos_freqs: int, dir_freqs: int):
        super().__init__()
        self.pos_freqs, self.dir_freqs = pos_freqs, dir_freqs
        pos_dim, dir_dim = 3 * (1 + 2 * pos_freqs), 3 * (1 + 2 * dir_freqs)
        self.skip = depth // 2 if depth > 2 else None  # γ(x) enters again after this many layers
        layers = []
        for i in range(depth):
            fan_in = pos_dim if i == 0 else width + (pos_dim if i == self.skip else 0)
            layers.append(nn.Linear(fan_in, width))
        self.layers = nn.ModuleList(layers)
        self.sigma = nn.Linear(width, 1)
        self.feature = nn.Linear(width, width)
        self.view = nn.Linear(width + dir_dim, width // 2)
        self.rgb = nn.Linear(width // 2, 3)

    def forward(self, points: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor]:
        gx = positional_encoding(points, self.pos_freqs)
        h = gx
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, gx], dim=-1)
            h = torch.relu(layer(h))
        sigma = torch.nn.functional.softplus(self.sigma(h))[..., 0]
        gd = positional_encoding(dirs, self.dir_freqs)
        v = torch.relu(self.view(torch.cat([self.feature(h), gd], dim=-1)))
        return sigma, torch.sigmoid(self.rgb(v))


def stratified_depths(near: Tensor, far: Tensor, count: int, perturb: bool) -> Tensor:  # [R], [R] -> [R, count]
    """One depth in each of ``count`` equal bins of [near, far]: uniform within the bin when ``perturb``,
    else its midpoint."""
    u = torch.rand(near.shape[0], count, device=near.device) if perturb else \
        torch.full((near.shape[0], count), 0.5, device=near.device)
    steps = (torch.arange(count, device=near.device, dtype=near.dtype)[None] + u) / count
    return near[:, None] + (far - near)[:, None] * steps


def sample_pdf(edges: Tensor, weights: Tensor, count: int, perturb: bool) -> Tensor:
    """Inverse transform sampling of the piecewise-constant pdf with ``weights`` [R, B] on the bins between
    ``edges`` [R, B + 1]: ``count`` depths per ray, sorted (u uniform when ``perturb``, evenly spaced else)."""
    w = weights + 1e-5  # keeps every bin reachable (and the cdf strictly increasing)
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), dim=-1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], dim=-1)  # [R, B + 1]
    if perturb:
        u = torch.rand(weights.shape[0], count, device=weights.device)
    else:
        u = torch.linspace(0.5 / count, 1 - 0.5 / count, count, device=weights.device).expand(weights.shape[0], count)
    u = u.contiguous()
    hi = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    lo = hi - 1
    c_lo, c_hi = cdf.gather(-1, lo), cdf.gather(-1, hi)
    e_lo, e_hi = edges.gather(-1, lo), edges.gather(-1, hi)
    frac = (u - c_lo) / (c_hi - c_lo).clamp_min(1e-12)
    return (e_lo + frac * (e_hi - e_lo)).sort(dim=-1).values


def composite(t: Tensor, far: Tensor, sigma: Tensor, rgb: Tensor, dir_norm: Tensor) -> tuple[Tensor, Tensor]:
    """Weights w_i = T_i α_i [R, S] and colour Σ w_i c_i [R, 3] of samples at sorted depths ``t`` [R, S]."""
    delta = torch.cat([t[:, 1:] - t[:, :-1], (far[:, None] - t[:, -1:]).clamp_min(0)], dim=-1)
    alpha = 1 - torch.exp(-sigma * delta * dir_norm[:, None])
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha + 1e-10], dim=-1), dim=-1)[:, :-1]
    weights = alpha * trans
    return weights, (weights[..., None] * rgb).sum(dim=1)


class NerfModel(ModelHooks):
    """Coarse and fine radiance MLPs with a learned background colour; no Gaussians, no medium."""

    name = "nerf"
    gaussians = None
    num_gaussians = 0
    rays_per_step: int  # the train loop samples this many rays per step instead of rendering a view

    def __init__(self, config: NerfOptions, center: np.ndarray, radius: float, points: np.ndarray,
                 background: tuple[float, float, float], learn_background: bool):
        self.config = config
        self.rays_per_step = config.ray_batch
        self.coarse = RadianceMLP(config.width, config.depth, config.pos_freqs, config.dir_freqs)
        self.fine = RadianceMLP(config.width, config.depth, config.pos_freqs, config.dir_freqs) \
            if config.fine_samples else None
        self.center = torch.tensor(np.asarray(center, np.float32))
        self.radius = float(radius)
        self.points = torch.tensor(np.asarray(points, np.float32))  # the seed cloud, for near/far
        self.background = nn.Parameter(torch.tensor(background, dtype=torch.float32), requires_grad=learn_background)
        self.learn_background = learn_background
        self.device = torch.device("cpu")
        self.train_cameras: dict[int, tuple[Camera, float, float]] = {}  # view -> (camera, near, far)

    # ---- the model interface ----
    def to(self, device: torch.device | str) -> "NerfModel":
        self.device = torch.device(device)
        for net in self.networks():
            net.to(self.device)
        self.center, self.points = self.center.to(self.device), self.points.to(self.device)
        self.background = nn.Parameter(self.background.detach().to(self.device), requires_grad=self.learn_background)
        self.train_cameras = {i: (replace(c, viewmat=c.viewmat.to(self.device), K=c.K.to(self.device)), n, f)
                              for i, (c, n, f) in self.train_cameras.items()}
        return self

    def networks(self) -> list[RadianceMLP]:
        return [self.coarse] + ([self.fine] if self.fine is not None else [])

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for net in self.networks() for p in net.parameters())

    def attach(self, dataset, train_views: list[int]) -> None:
        for i in train_views:
            cam = camera_from_view(dataset.views[i], self.device)
            self.train_cameras[i] = (cam, *self.bounds(cam))

    def param_groups(self) -> list[dict[str, Any]]:
        cfg = self.config
        params = [p for net in self.networks() for p in net.parameters()]
        # Adam's usual epsilon for the MLPs (the loop's 1e-15 is 3DGS's, for parameters with tiny gradients)
        groups = [{"name": "nerf_mlp", "params": params, "lr": cfg.lr, "lr_final": cfg.lr_final, "eps": 1e-8}]
        if self.learn_background:
            groups.append({"name": "background", "params": [self.background], "lr": 1e-2})
        return groups

    def to_ply(self) -> GaussianPly | None:
        return None  # a NeRF has no Gaussians to write

    def state_dict(self) -> dict[str, Any]:
        state = {"coarse": {k: v.detach().clone() for k, v in self.coarse.state_dict().items()},
                 "background": self.background.detach().clone()}
        if self.fine is not None:
            state["fine"] = {k: v.detach().clone() for k, v in self.fine.state_dict().items()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.coarse.load_state_dict(state["coarse"])
        if self.fine is not None:
            self.fine.load_state_dict(state["fine"])
        self.background = nn.Parameter(state["background"].to(self.device).clone(),
                                       requires_grad=self.learn_background)

    # ---- rays ----
    @torch.no_grad()
    def bounds(self, camera: Camera) -> tuple[float, float]:
        """(near, far) z-depths of ``camera`` from the seed points it sees (all points in front of it when
        it sees fewer than 10)."""
        rot, t = camera.viewmat[:3, :3], camera.viewmat[:3, 3]
        cam = self.points @ rot.T + t
        z = cam[:, 2]
        front = z > 1e-6
        fx, fy, cx, cy = camera.intrinsics
        u = cam[:, 0] / z.clamp_min(1e-6) * fx + cx
        v = cam[:, 1] / z.clamp_min(1e-6) * fy + cy
        inside = front & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        depths = z[inside] if int(inside.sum()) >= 10 else z[front]
        if depths.numel() == 0:
            return 0.05 * self.radius, 4.0 * self.radius
        lo, hi = torch.quantile(depths, torch.tensor([0.01, 0.99], device=depths.device)).tolist()
        near = max(self.config.near_scale * lo, 1e-3 * self.radius)
        return near, max(self.config.far_scale * hi, near * 1.01)

    def render_rays(self, origins: Tensor, dirs: Tensor, near: Tensor, far: Tensor, *, perturb: bool) -> RayRender:
        """Colour, depth and opacity of rays o + t·d, t in [near, far] (z-depths); ``aux`` holds the
        coarse colour when there is a fine network."""
        cfg = self.config
        norm = dirs.norm(dim=-1)
        unit = dirs / norm[:, None]

        def field(net: RadianceMLP, t: Tensor) -> tuple[Tensor, Tensor]:
            pts = (origins[:, None] + t[..., None] * dirs[:, None] - self.center) / self.radius
            return net(pts, unit[:, None].expand_as(pts))

        t_c = stratified_depths(near, far, cfg.samples, perturb)
        sigma, rgb = field(self.coarse, t_c)
        w_c, col_c = composite(t_c, far, sigma, rgb, norm)
        t_f, w_f, col_f = t_c, w_c, col_c
        aux = {}
        if self.fine is not None:
            mids = 0.5 * (t_c[:, 1:] + t_c[:, :-1])
            edges = torch.cat([near[:, None], mids, far[:, None]], dim=-1)  # each coarse sample's interval
            extra = sample_pdf(edges, w_c.detach(), cfg.fine_samples, perturb)
            t_f = torch.cat([t_c, extra], dim=-1).sort(dim=-1).values
            sigma, rgb = field(self.fine, t_f)
            w_f, col_f = composite(t_f, far, sigma, rgb, norm)
            aux["coarse"] = col_c + (1 - w_c.sum(-1, keepdim=True)) * self.background
        acc = w_f.sum(-1, keepdim=True)
        depth = torch.where(acc > _EPS_WEIGHT, (w_f * t_f).sum(-1, keepdim=True) / acc.clamp_min(_EPS_WEIGHT),
                            torch.zeros_like(acc))
        return RayRender(rgb=col_f + (1 - acc) * self.background, depth=depth, alpha=acc, aux=aux)

    def train_rays(self, views: Tensor, pixels: Tensor) -> RayRender:
        """The render of integer ``pixels`` [B, 2] of training ``views`` [B] (sorted by view, as
        `RaySampler` gives them), with stratified samples."""
        origins, dirs, near, far = [], [], [], []
        bounds = views.unique_consecutive(return_counts=True)
        start = 0
        for v, count in zip(*(b.tolist() for b in bounds)):
            camera, n, f = self.train_cameras[v]
            o, d = pixel_rays(camera, pixels[start:start + count].to(self.device).float() + 0.5)
            origins.append(o)
            dirs.append(d)
            near.append(torch.full((count,), n, device=self.device))
            far.append(torch.full((count,), f, device=self.device))
            start += count
        return self.render_rays(torch.cat(origins), torch.cat(dirs), torch.cat(near), torch.cat(far), perturb=True)

    def _render_centres(self, camera: Camera, centres: Tensor) -> RayRender:
        """Rays through the pixel positions ``centres`` [P, 2], ``chunk`` at a time, deterministic samples."""
        near, far = self.bounds(camera)
        parts = []
        for start in range(0, centres.shape[0], self.config.chunk):
            px = centres[start:start + self.config.chunk]
            o, d = pixel_rays(camera, px)
            n = torch.full((px.shape[0],), near, device=self.device)
            parts.append(self.render_rays(o, d, n, torch.full_like(n, far), perturb=False))
        return RayRender(rgb=torch.cat([p.rgb for p in parts]), depth=torch.cat([p.depth for p in parts]),
                         alpha=torch.cat([p.alpha for p in parts]))

    def render_pixels(self, camera: Camera, pixels: Tensor) -> tuple[Tensor, Tensor]:
        """(clean colour [P, 3], depth [P]) at integer ``pixels`` [P, 2] (x, y): the values of those pixels in
        `render` (eval reads only the SfM anchors' pixels of the views it does not score as images)."""
        out = self._render_centres(camera, pixels.float() + 0.5)
        return out.rgb, out.depth[:, 0]

    def render(self, camera: Camera, *, sh_degree: int = 0, backend: str = "auto", components: bool = False) -> Render:
        """A whole image. ``sh_degree`` and ``backend`` are the Gaussian models' arguments and are ignored."""
        out = self._render_centres(camera, image_pixels(camera.width, camera.height, self.device))
        shape = (camera.height, camera.width)
        rgb_t = out.rgb.reshape(*shape, 3)
        render = Render(rgb=rgb_t, alpha=out.alpha.reshape(*shape, 1), depth=out.depth.reshape(*shape, 1))
        if components:  # clear air: the clean image is the render, no medium, τ = 1
            render = replace(render, clean=rgb_t, surface=rgb_t, medium=torch.zeros_like(rgb_t),
                             transmission=torch.ones_like(rgb_t))
        return render


def build_nerf(init: GaussianPly, dataset, cfg) -> NerfModel:
    """From the seed cloud (near/far, the bounding sphere) and the dataset's scene normalisation."""
    config = cfg.model_options if cfg.model_options is not None else NerfOptions()
    points = np.asarray(init.means, np.float32)
    center = np.asarray(dataset.scene_center, np.float32)
    centres = np.stack([np.asarray(v.center, np.float32) for v in dataset.views]) if dataset.views else points[:1]
    reach = np.concatenate([np.linalg.norm(points - center, axis=1), np.linalg.norm(centres - center, axis=1)])
    radius = float(np.quantile(reach, 0.99)) * 1.05 if reach.size else float(dataset.scene_radius)
    return NerfModel(config, center, max(radius, 1e-6), points, tuple(cfg.background), cfg.learn_background)


SPEC = ModelSpec(name="nerf", summary="NeRF (MLPs with positional encoding, hierarchical sampling) in clear air",
                 build=build_nerf, options=NerfOptions, device_defaults=nerf_defaults, trains_on_rays=True,
                 has_gaussians=False)
