"""`--model` names → model builders, and the small interface the train loop relies on.

A model is built from the seed Gaussians and the dataset, renders one camera into named images, hands
the optimiser its parameter groups (each with a ``name`` and base ``lr``; an ``lr_final`` asks for
exponential decay to that value over the run) and round-trips through ``state_dict``. Models with
Gaussians expose them as ``gaussians`` (a ParameterDict the density strategy edits in place).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import Tensor

from ..io.ply import GaussianPly
from ..raster import Camera, GaussianParams, rasterize
from . import gaussians as G


@dataclass(frozen=True)
class Render:
    rgb: Tensor  # [H, W, 3] what the camera sees (the image the photometric loss compares)
    alpha: Tensor  # [H, W, 1]
    depth: Tensor  # [H, W, 1]
    means2d: Tensor | None = None  # [N, 2] projected centres; .grad holds dL/d(means2d) after backward
    radii: Tensor | None = None  # [N] int32, 0 where culled (both None for a model without Gaussians)
    # With ``components=True`` (SPEC §1): Ĵ, Î_surf, Î_vol and the transmission, each [H, W, 3].
    # Training renders of a medium model carry only the transmission, as its mean over RGB, [H, W, 1].
    clean: Tensor | None = None  # Ĵ = Σ T_i α_i c_i + T_N · (clean colour of what lies beyond: the sky)
    surface: Tensor | None = None  # Î_surf = Σ T_i α_i τ_i c_i
    medium: Tensor | None = None  # Î_vol = Σ T_i α_i (1 − τ_i) A_i + T_N A_∞
    transmission: Tensor | None = None  # Σ T_i α_i τ_i + T_N τ(far)
    # Medium models: the view's medium evaluation (``medium_view.FrustumMedium`` / ``ExactMedium``), so that
    # terms can read τ and S at other points of this view without integrating again.
    medium_view: Any = None


@dataclass(frozen=True)
class RayRender:
    """A batch of rays rendered by a model trained on rays (``rays_per_step``): each [B, C]."""

    rgb: Tensor  # [B, 3]
    depth: Tensor  # [B, 1]
    alpha: Tensor  # [B, 1]
    # other predictions of the same colours (NeRF's coarse network), each added to the loss with weight 1
    aux: dict[str, Tensor] = field(default_factory=dict)


class Model(Protocol):
    name: str
    gaussians: torch.nn.ParameterDict | None
    device: torch.device  # where its parameters are (and its renders come out)

    def render(self, camera: Camera, *, sh_degree: int, backend: str, components: bool = False) -> Render: ...
    def param_groups(self) -> list[dict[str, Any]]: ...
    # Called once before training with the views it trains on (models whose terms need the SfM tracks).
    def attach(self, dataset, train_views: list[int]) -> None: ...
    # The render of training view ``view`` -> extra loss terms by name, as (weight, unweighted value);
    # the loop adds weight · value and logs the value as loss_<name>.
    def regularizers(self, render: Render, view: int) -> dict[str, tuple[float, Tensor]]: ...
    def log_values(self) -> dict[str, Any]: ...  # extra metrics.jsonl fields at a logged step
    # Steps of more than one view (``--batch-size``, several ranks): ``begin_batch(size)`` once per step on
    # every rank, then ``begin_view(slot)`` before slot k's render; a model whose terms draw random numbers
    # takes slot k's draws from a stream that depends only on the step and k, so that the same views give
    # the same numbers however the batch is split over ranks. Not called for one-view steps.
    # ``end_batch()`` closes the step; a model whose terms keep per-view caches (``full``) holds their
    # writes until then, so every view of the step reads them as the step began. ``shared_buffers()`` lists
    # those caches: after each step the loop merges the rows each rank wrote into every rank's copy.
    def begin_batch(self, size: int) -> None: ...
    def begin_view(self, slot: int) -> None: ...
    def end_batch(self) -> None: ...
    def shared_buffers(self) -> list[Tensor]: ...
    def artifacts(self) -> dict[str, dict[str, Any]]: ...  # JSON files for the run folder, by name
    # The medium sampled on a regular grid over its box (arrays for medium.npz), None without a medium.
    def medium_grid(self, resolution: int) -> dict[str, np.ndarray] | None: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...
    def to_ply(self) -> GaussianPly | None: ...  # None: the model has no Gaussians
    # Models trained on rays (NeRF) set ``rays_per_step`` > 0 and render a batch of training pixels with
    # ``train_rays(views [B], pixels [B, 2])`` -> RayRender; the others render one whole view per step.
    # Optional, for models whose whole image is costly: ``render_pixels(camera, pixels [P, 2])`` -> (clean
    # [P, 3], depth [P]) at integer pixels, the same values as in ``render`` (eval uses it for the anchors).


@dataclass(frozen=True)
class GaussianLearningRates:
    """3DGS rates (SPEC §5); ``means`` is multiplied by the scene extent and decays to ``means_final``."""

    means: float = 1.6e-4
    means_final: float = 1.6e-6
    sh_dc: float = 2.5e-3
    sh_rest: float = 2.5e-3 / 20  # 3DGS: higher SH bands learn 20× slower than the DC term
    opacity: float = 5e-2
    scales: float = 5e-3
    quats: float = 1e-3
    background: float = 1e-2  # the learned background colour (not a 3DGS parameter)


def camera_from_view(view, device: torch.device | str = "cpu") -> Camera:
    """The rasterizer camera of a dataset `View` (COLMAP world-to-camera, OpenCV axes)."""
    return Camera(
        viewmat=torch.tensor(np.asarray(view.cam_from_world), dtype=torch.float32, device=device),
        K=torch.tensor(np.asarray(view.K), dtype=torch.float32, device=device),
        width=int(view.width),
        height=int(view.height),
    )


class ModelHooks:
    """The interface's optional hooks as no-ops, for models that have no such thing (no extra terms, no
    logged values or files, no medium)."""

    def attach(self, dataset, train_views: list[int]) -> None:
        pass

    def regularizers(self, render, view: int) -> dict[str, tuple[float, Tensor]]:
        return {}

    def begin_batch(self, size: int) -> None:
        pass

    def begin_view(self, slot: int) -> None:
        pass

    def end_batch(self) -> None:
        pass

    def shared_buffers(self) -> list[Tensor]:
        return []

    def log_values(self) -> dict[str, Any]:
        return {}

    def artifacts(self) -> dict[str, dict[str, Any]]:
        return {}

    def medium_grid(self, resolution: int) -> dict[str, np.ndarray] | None:
        return None


class GaussianSplatModel(ModelHooks):
    """Plain 3D Gaussian splatting in clear air: τ = 1, A = 0, plus a background colour (SPEC §4),
    learned by default so that sky and haze need no Gaussians."""

    name = "3dgs"
    rays_per_step = 0  # trained on whole views (see Model)

    def __init__(self, params: dict[str, Tensor], extent: float, lrs: GaussianLearningRates,
                 background: tuple[float, float, float] = (0.0, 0.0, 0.0), learn_background: bool = False):
        G.check_params(params)
        self.gaussians = torch.nn.ParameterDict({k: torch.nn.Parameter(params[k].contiguous()) for k in G.PARAM_NAMES})
        self.extent = float(extent)
        self.lrs = lrs
        self.background = torch.nn.Parameter(torch.tensor(background, dtype=torch.float32),
                                             requires_grad=learn_background)
        self.learn_background = learn_background
        self.device = torch.device("cpu")

    def to(self, device: torch.device | str) -> "GaussianSplatModel":
        """Move the parameters (before the optimiser is built on them)."""
        self.device = torch.device(device)
        for k in G.PARAM_NAMES:
            self.gaussians[k] = torch.nn.Parameter(self.gaussians[k].detach().to(self.device).contiguous())
        self.background = torch.nn.Parameter(self.background.detach().to(self.device),
                                             requires_grad=self.learn_background)
        return self

    @property
    def num_gaussians(self) -> int:
        return int(self.gaussians["means"].shape[0])

    def splats(self, camera: Camera, sh_degree: int) -> tuple[GaussianParams, Tensor]:
        """The rasterizer's Gaussians and their clean colours c_i [N, 3] toward ``camera``."""
        p = self.gaussians
        dirs = p["means"] - camera.center
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        colors = G.sh_to_rgb(p["sh_dc"], p["sh_rest"], dirs, sh_degree)
        params = GaussianParams(means=p["means"], quats=p["quats"], scales=G.scales(p), opacities=G.opacity(p))
        return params, colors

    def render(self, camera: Camera, *, sh_degree: int, backend: str = "auto", components: bool = False) -> Render:
        """Clear air: τ = 1 and no medium, so Ĵ = Î_surf = the render and Î_vol = 0."""
        params, colors = self.splats(camera, sh_degree)
        out = rasterize(params, camera, colors, backend=backend, background=self.background)
        render = Render(rgb=out.colors, alpha=out.alpha, depth=out.depth, means2d=out.means2d, radii=out.radii)
        if components:
            render = replace(render, clean=out.colors, surface=out.colors, medium=torch.zeros_like(out.colors),
                             transmission=torch.ones_like(out.colors))
        return render

    def param_groups(self) -> list[dict[str, Any]]:
        lr = self.lrs
        rates = {
            "means": lr.means * self.extent, "sh_dc": lr.sh_dc, "sh_rest": lr.sh_rest,
            "opacity_logits": lr.opacity, "log_scales": lr.scales, "quats": lr.quats,
        }
        groups = [{"name": k, "params": [self.gaussians[k]], "lr": rates[k]} for k in G.PARAM_NAMES]
        groups[0]["lr_final"] = lr.means_final * self.extent
        if self.learn_background:
            groups.append({"name": "background", "params": [self.background], "lr": lr.background})
        return groups

    def state_dict(self) -> dict[str, Any]:
        return {"gaussians": {k: v.detach().clone() for k, v in self.gaussians.items()},
                "background": self.background.detach().clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        params = state["gaussians"]
        G.check_params(params)
        for k in G.PARAM_NAMES:
            self.gaussians[k] = torch.nn.Parameter(params[k].to(self.device).clone().contiguous())
        self.background = torch.nn.Parameter(state["background"].to(self.device).clone(),
                                             requires_grad=self.learn_background)

    def to_ply(self) -> GaussianPly:
        return G.params_to_ply(dict(self.gaussians.items()))


def build_3dgs(init: GaussianPly, dataset, cfg) -> GaussianSplatModel:
    """From the seed PLY: SH padded to degree ``cfg.max_sh_degree``; extent = 1.1 × camera radius (3DGS)."""
    params = G.params_from_ply(init, cfg.max_sh_degree)
    return GaussianSplatModel(params, scene_extent(dataset), cfg.learning_rates, tuple(cfg.background),
                              cfg.learn_background)


def scene_extent(dataset) -> float:
    return 1.1 * float(dataset.scene_radius)


def _build_hybrid(init: GaussianPly, dataset, cfg) -> Model:
    from .hybrid import build_hybrid

    return build_hybrid(init, dataset, cfg)


def _build_full(init: GaussianPly, dataset, cfg) -> Model:
    from .full import build_full

    return build_full(init, dataset, cfg)


def _build_nerf(init: GaussianPly, dataset, cfg) -> Model:
    from .nerf import build_nerf

    return build_nerf(init, dataset, cfg)


MODELS: dict[str, Callable[..., Model]] = {"nerf": _build_nerf, "3dgs": build_3dgs, "hybrid": _build_hybrid,
                                           "full": _build_full}
# models with a medium branch (they take --medium and the medium options)
MEDIUM_MODELS = frozenset({"hybrid", "full"})
# models with the consistency terms of SPEC §3 (they take --no-hl/--no-mf/--no-fr and the λs)
CONSISTENCY_MODELS = frozenset({"full"})
# models trained on ray batches (they take the NeRF options)
RAY_MODELS = frozenset({"nerf"})
