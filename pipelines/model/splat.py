"""`--model 3dgs`: plain 3D Gaussian splatting in clear air (SPEC §4): τ = 1, A = 0, a background colour."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from ..io.ply import GaussianPly
from ..raster import Camera, GaussianParams, rasterize
from . import gaussians as G
from .appearance import APPEARANCE_INITS, APPEARANCES, ViewAppearance
from .base import ModelHooks, ModelOptions, ModelSpec, Render, option
from .gaussians import GaussianLearningRates, scene_extent


@dataclass(frozen=True)
class SplatOptions(ModelOptions):
    """What every Gaussian model has: the per-view appearance of SPEC §4 (recorded in the train manifest)."""

    appearance: str = option("none", "--appearance", "Per-view appearance: none, or an affine colour map "
                             "(3×3 and an offset) of each training view's render, for photos whose exposure "
                             "or white balance changes.", choices=APPEARANCES)
    appearance_lr: float = option(2e-2, "--appearance-lr", "Learning rate of the per-view colour maps, "
                                  "decayed 10× over the run.")
    appearance_pull: float = option(1e-2, "--appearance-pull", "Weight of the L2 pull of each colour map "
                                    "toward the identity.")
    appearance_init: str = option("tracks", "--appearance-init", "Where the colour maps start: each view's RGB "
                                  "gain read off the SfM tracks, also divided out of the colours the medium "
                                  "and the seed start from (tracks), or the identity.",
                                  choices=APPEARANCE_INITS)

    def check(self) -> None:
        if self.appearance not in APPEARANCES:
            raise ValueError(f"--appearance must be one of {', '.join(APPEARANCES)}, got {self.appearance!r}")
        if not self.appearance_lr > 0:
            raise ValueError(f"--appearance-lr must be positive, got {self.appearance_lr}")
        if self.appearance_init not in APPEARANCE_INITS:
            raise ValueError(f"--appearance-init must be one of {', '.join(APPEARANCE_INITS)}, "
                             f"got {self.appearance_init!r}")
        if self.appearance_pull < 0:
            raise ValueError(f"--appearance-pull must be ≥ 0, got {self.appearance_pull}")

    def for_checkpoint(self) -> "SplatOptions":
        # the checkpoint holds the colour maps: no gains to read off the tracks
        return replace(self, appearance_init="identity")


def start_gains(dataset, train_views: list[int], options: SplatOptions) -> dict[int, Any] | None:
    """The training views' RGB gains the colour maps start at (`view_gains.estimate_view_gains`), or None:
    ``--appearance none``, ``--appearance-init identity``, or a dataset loaded without its photos."""
    if options.appearance != "affine" or options.appearance_init != "tracks" or not dataset.images:
        return None
    from ..common.console import info
    from .view_gains import estimate_view_gains

    gains = estimate_view_gains(dataset, train_views)
    spread = max(float(abs(g - 1).max()) for g in gains.values()) if gains else 0.0
    info(f"train: per-view RGB gains of {len(gains)} training views read off the SfM tracks "
         f"(at most {100 * spread:.1f} % from their mean); the colour maps start there")
    return gains


class GaussianSplatModel(ModelHooks):
    """Plain 3D Gaussian splatting in clear air: τ = 1, A = 0, plus a background colour (SPEC §4),
    learned by default so that sky and haze need no Gaussians."""

    name = "3dgs"

    def __init__(self, params: dict[str, Tensor], extent: float, lrs: GaussianLearningRates,
                 background: tuple[float, float, float] = (0.0, 0.0, 0.0), learn_background: bool = False,
                 options: SplatOptions | None = None):
        G.check_params(params)
        self.splat_options = options or SplatOptions()
        self.appearance: ViewAppearance | None = None  # made by attach() with --appearance affine
        # view index -> RGB gain the maps start at (`view_gains`); estimated in attach() unless the build did
        self.start_gains: dict[int, Any] | None = None
        self._view_names: dict[int, str] = {}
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
        if self.appearance is not None:
            self.appearance.to(self.device)
        return self

    def attach(self, dataset, train_views: list[int]) -> None:
        if self.splat_options.appearance == "affine":
            gains = self.start_gains
            if gains is None:
                gains = start_gains(dataset, train_views, self.splat_options)
            self.appearance = ViewAppearance(train_views, self.device, gains=gains)
            self._view_names = {int(v): dataset.views[v].name for v in train_views}

    def photo(self, render: Render, view: int) -> Tensor:
        """The image compared with training view ``view``'s photo: the render through the view's colour map."""
        return render.rgb if self.appearance is None else self.appearance.apply(render.rgb, view)

    def regularizers(self, render: Render, view: int) -> dict[str, tuple[float, Tensor]]:
        if self.appearance is None:
            return {}
        pull = self.appearance.pull(view)
        return {} if pull is None else {"appearance": (self.splat_options.appearance_pull, pull)}

    @property
    def num_gaussians(self) -> int:
        return int(self.gaussians["means"].shape[0])

    @property
    def num_parameters(self) -> int:
        return sum(int(p.numel()) for p in self.gaussians.values())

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
        if self.appearance is not None:
            rate = self.splat_options.appearance_lr
            groups.append({"name": "appearance", "params": self.appearance.params, "lr": rate,
                           "lr_final": rate / 10})
        return groups

    def state_dict(self) -> dict[str, Any]:
        state = {"gaussians": {k: v.detach().clone() for k, v in self.gaussians.items()},
                 "background": self.background.detach().clone()}
        if self.appearance is not None:  # --appearance none: the checkpoint is what it always was
            state["appearance"] = self.appearance.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        params = state["gaussians"]
        G.check_params(params)
        for k in G.PARAM_NAMES:
            self.gaussians[k] = torch.nn.Parameter(params[k].to(self.device).clone().contiguous())
        self.background = torch.nn.Parameter(state["background"].to(self.device).clone(),
                                             requires_grad=self.learn_background)
        saved = state.get("appearance")
        if saved is not None:
            if self.appearance is None:  # render / eval: built without attach(); test views use the identity
                self.appearance = ViewAppearance(saved["views"], self.device)
            self.appearance.load_state_dict(saved)

    def artifacts(self) -> dict[str, dict[str, Any]]:
        if self.appearance is None:
            return {}
        maps = {self._view_names.get(v, str(v)): {"matrix": m, "offset": b}
                for v, (m, b) in self.appearance.matrices().items()}
        return {"appearance.json": {"appearance": "affine", "definition": "C' = matrix @ C + offset, per training "
                                    "view, applied to the rendered photo only (not the clean render)",
                                    "views": maps}}

    def to_ply(self) -> GaussianPly:
        return G.params_to_ply(dict(self.gaussians.items()))


def build_3dgs(init: GaussianPly, dataset, cfg) -> GaussianSplatModel:
    """From the seed PLY: SH padded to degree ``cfg.max_sh_degree``; extent = 1.1 × camera radius (3DGS)."""
    params = G.params_from_ply(init, cfg.max_sh_degree)
    return GaussianSplatModel(params, scene_extent(dataset), cfg.learning_rates, tuple(cfg.background),
                              cfg.learn_background, options=cfg.model_options)


SPEC = ModelSpec(name="3dgs", summary="3D Gaussian splatting in clear air (a learned background colour)",
                 build=build_3dgs, options=SplatOptions)
