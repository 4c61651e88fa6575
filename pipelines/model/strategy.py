"""Adaptive density control of 3D Gaussians (3DGS, Kerbl et al. 2023 §5.2) as a strategy object.

Hyper-parameters live in `DensifyConfig`; everything that changes while training lives in an explicit
``state`` dict of tensors (saved in checkpoints):

    grad2d [N]      Σ over the steps a Gaussian was visible of ‖dL/d(mean2d)‖, in NDC units
                    (the pixel gradient times (W/2, H/2), so the 3DGS threshold 2e-4 applies)
    count [N]       number of those steps
    max_radii [N]   largest projected 3-sigma radius seen, as a fraction of max(W, H)

Steps are counted from 1 (step s = the s-th optimiser update). With the 3DGS defaults:

    statistics      every step s < refine_stop
    refine          refine_start < s < refine_stop, s % refine_every == 0, s % reset_every >= pause_after_reset
                      clone  mean gradient ≥ grad_threshold and max scale ≤ percent_dense · extent
                      split  mean gradient ≥ grad_threshold and max scale > percent_dense · extent
                             (split_count children sampled from the Gaussian, scales / (0.8 · split_count))
                      prune  opacity < prune_opacity; after the first reset (s > reset_every) also max
                             radius > prune_screen_fraction of the image or max scale > prune_world_fraction · extent
    opacity reset   0 < s < refine_stop, s % reset_every == 0: opacity = min(opacity, reset_opacity)

Every grow/prune op rewrites the Adam moments of every Gaussian parameter the same way (new rows start
at zero moments), so the optimiser keeps tracking the right Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ..common.rotations import quat_to_rotmat
from .gaussians import PARAM_NAMES

REFERENCE_STEPS = 30_000  # the 3DGS schedule below is tuned for this many steps


@dataclass(frozen=True)
class DensifyConfig:
    enabled: bool = True
    refine_start: int = 500
    refine_stop: int = 15_000
    refine_every: int = 100
    reset_every: int = 3_000
    pause_after_reset: int = 0  # no refinement for this many steps after each reset
    grad_threshold: float = 2e-4
    percent_dense: float = 0.01  # of the scene extent: clone below, split above
    prune_opacity: float = 0.005
    prune_screen_fraction: float = 0.15  # of max(W, H), projected 3-sigma radius
    prune_world_fraction: float = 0.1  # of the scene extent, largest scale
    reset_opacity: float = 0.01
    split_count: int = 2
    split_shrink: float = 0.8
    max_gaussians: int = 0  # 0: no cap; otherwise growth stops at this many

    def __post_init__(self) -> None:
        for name in ("refine_every", "reset_every", "split_count"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.refine_start < 0 or self.refine_stop < 0 or self.pause_after_reset < 0:
            raise ValueError("refine_start, refine_stop and pause_after_reset must be ≥ 0")

    def scaled_to(self, max_steps: int) -> "DensifyConfig":
        """The schedule compressed for a run shorter than 30k steps (f = max_steps / 30k): refine_start,
        refine_stop, reset_every (at least 2 · refine_every) and pause_after_reset scale by f, while
        refine_every stays (statistics averaged over fewer steps are noisier, and more frequent
        refinement compounds growth)."""
        f = min(1.0, max_steps / REFERENCE_STEPS)
        if f == 1.0:
            return self
        return replace(
            self,
            refine_start=round(self.refine_start * f),
            refine_stop=round(self.refine_stop * f),
            reset_every=max(2 * self.refine_every, round(self.reset_every * f)),
            pause_after_reset=round(self.pause_after_reset * f),
        )

    # ---- the schedule (pure functions of the step, tested at exact steps) ----
    def collects_stats(self, step: int) -> bool:
        return self.enabled and step < self.refine_stop

    def refines(self, step: int) -> bool:
        return (
            self.enabled
            and self.refine_start < step < self.refine_stop
            and step % self.refine_every == 0
            and (step % self.reset_every) >= self.pause_after_reset
        )

    def resets_opacity(self, step: int) -> bool:
        # written with explicit parentheses: gsplat 1.5.3's `step % n == 0 & step > 0` never fired
        return self.enabled and (step > 0) and (step % self.reset_every == 0) and (step < self.refine_stop)

    def prunes_large(self, step: int) -> bool:
        return step > self.reset_every


def _logit(p: Tensor) -> Tensor:
    return torch.log(p / (1 - p))


class DensityStrategy:
    """3DGS density control. Call order per step:

        render → step_pre_backward → loss.backward() → step_post_backward (statistics)
        → optimizer.step(); optimizer.zero_grad() → step_post_optimizer (refine / reset)
    """

    def __init__(self, cfg: DensifyConfig, extent: float, num_gaussians: int,
                 device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.extent = float(extent)
        self.device = torch.device(device)  # where the Gaussians live; the statistics live there too
        self.state: dict[str, Tensor] = self.initial_state(num_gaussians, self.device)

    @staticmethod
    def initial_state(n: int, device: torch.device | str = "cpu") -> dict[str, Tensor]:
        return {key: torch.zeros(n, device=device) for key in ("grad2d", "count", "max_radii")}

    def state_dict(self) -> dict[str, Tensor]:
        return {k: v.clone() for k, v in self.state.items()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        missing = {"grad2d", "count", "max_radii"} - set(state)
        if missing:
            raise ValueError(f"strategy state lacks {sorted(missing)}")
        self.state = {k: state[k].to(self.device).clone() for k in ("grad2d", "count", "max_radii")}

    # ---- hooks ----
    def step_pre_backward(self, means2d: Tensor) -> None:
        """Make sure dL/d(means2d) is kept (the rasterizer hands a leaf; a non-leaf needs retain_grad)."""
        if means2d.requires_grad and not means2d.is_leaf:
            means2d.retain_grad()

    @torch.no_grad()
    def step_post_backward(self, step: int, means2d: Tensor, radii: Tensor, width: int, height: int) -> None:
        """Accumulate view-space gradient norms and the largest screen radius of visible Gaussians (one view;
        for several, sum their ``view_statistics`` and ``add_statistics`` once, as the train loop does)."""
        if not self.cfg.collects_stats(step):
            return
        self.add_statistics(*self.view_statistics(means2d, radii, width, height))

    @torch.no_grad()
    def view_statistics(self, means2d: Tensor, radii: Tensor, width: int, height: int,
                        grad_scale: float = 1.0) -> tuple[Tensor, Tensor, Tensor]:
        """One render's contribution (grad2d [N], count [N], radius fraction [N]) without adding it.

        ``grad_scale`` undoes a loss that is the mean over B views (B: each view's own gradient counts, as
        gsplat's strategy multiplies by the number of cameras). Several views' contributions are summed
        (the radii maxed) before :meth:`add_statistics`, in one process or across ranks."""
        grad = means2d.grad
        if grad is None:
            raise RuntimeError("means2d has no gradient; call step_pre_backward before backward")
        n = grad.shape[0]
        if n != self.state["grad2d"].shape[0]:
            raise RuntimeError(f"strategy state tracks {self.state['grad2d'].shape[0]} Gaussians, render has {n}")
        ndc = grad * grad.new_tensor([width / 2.0, height / 2.0])
        if grad_scale != 1.0:
            ndc = ndc * grad_scale
        visible = radii > 0
        norm = torch.where(visible, ndc.norm(dim=-1), 0.0)
        frac = torch.where(visible, radii.float() / float(max(width, height)), 0.0)
        return norm, visible.to(norm.dtype), frac

    @torch.no_grad()
    def add_statistics(self, grad2d: Tensor, count: Tensor, radius_frac: Tensor) -> None:
        self.state["grad2d"] += grad2d
        self.state["count"] += count
        self.state["max_radii"] = torch.maximum(self.state["max_radii"], radius_frac)

    @torch.no_grad()
    def step_post_optimizer(
        self, step: int, params: torch.nn.ParameterDict, optimizer: torch.optim.Optimizer, generator: torch.Generator
    ) -> dict[str, int]:
        """Refine and/or reset opacities if the schedule says so; returns what was done."""
        report = {}
        if self.cfg.refines(step):
            report.update(self.refine(step, params, optimizer, generator))
        if self.cfg.resets_opacity(step):
            self.reset_opacity(params, optimizer)
            report["reset"] = 1
        return report

    # ---- operations ----
    def refine(self, step: int, params, optimizer, generator: torch.Generator) -> dict[str, int]:
        cfg = self.cfg
        n = params["means"].shape[0]
        mean_grad = self.state["grad2d"] / self.state["count"].clamp_min(1)
        high = mean_grad >= cfg.grad_threshold
        max_scale = torch.exp(params["log_scales"]).max(dim=-1).values
        small = max_scale <= cfg.percent_dense * self.extent
        clone, split = high & small, high & ~small
        if cfg.max_gaussians:
            clone, split = self._cap_growth(clone, split, mean_grad, n)

        clone_idx = clone.nonzero().flatten()
        split_idx = split.nonzero().flatten()
        new_rows = {name: [params[name][clone_idx]] for name in PARAM_NAMES}
        if split_idx.numel():
            k = cfg.split_count
            scales = torch.exp(params["log_scales"][split_idx]).repeat(k, 1)  # [kS, 3]
            rot = quat_to_rotmat(params["quats"][split_idx]).repeat(k, 1, 1)
            # drawn on the CPU generator (checkpointed with the run), then moved: same numbers on every device
            offsets = torch.randn(scales.shape, generator=generator, dtype=scales.dtype).to(scales.device) * scales
            children = {name: params[name][split_idx].repeat(k, *([1] * (params[name].dim() - 1)))
                        for name in PARAM_NAMES}
            children["means"] = children["means"] + (rot @ offsets[..., None])[..., 0]
            children["log_scales"] = torch.log(scales / (cfg.split_shrink * k))
            for name in PARAM_NAMES:
                new_rows[name].append(children[name])
        grown = {name: torch.cat(rows) for name, rows in new_rows.items()}
        num_new = grown["means"].shape[0]
        if num_new:
            self._append(params, optimizer, grown)

        # prune: the split originals, transparent ones and (after the first reset) oversized ones
        total = n + num_new
        device = params["means"].device
        remove = torch.zeros(total, dtype=torch.bool, device=device)
        remove[split_idx] = True
        alpha = torch.sigmoid(params["opacity_logits"])
        low_opacity = alpha < cfg.prune_opacity
        remove |= low_opacity
        large = torch.zeros(total, dtype=torch.bool, device=device)
        if cfg.prunes_large(step):
            radii = torch.cat([self.state["max_radii"], torch.zeros(num_new, device=device)])
            world = torch.exp(params["log_scales"]).max(dim=-1).values
            large = (radii > cfg.prune_screen_fraction) | (world > cfg.prune_world_fraction * self.extent)
            remove |= large
        if remove.any():
            self._keep(params, optimizer, ~remove)
        self.state = self.initial_state(params["means"].shape[0], device)
        return {"cloned": int(clone_idx.numel()), "split": int(split_idx.numel()),
                "pruned": int(remove.sum()) - int(split_idx.numel())}

    def _cap_growth(self, clone: Tensor, split: Tensor, mean_grad: Tensor, n: int) -> tuple[Tensor, Tensor]:
        # a split adds split_count - 1 Gaussians net, a clone adds one; keep the strongest gradients
        budget = self.cfg.max_gaussians - n
        if budget <= 0:
            return torch.zeros_like(clone), torch.zeros_like(split)
        cost = clone.float() + split.float() * (self.cfg.split_count - 1)
        if float(cost.sum()) <= budget:
            return clone, split
        order = torch.argsort(torch.where(clone | split, mean_grad, -1.0), descending=True, stable=True)
        keep = torch.zeros_like(clone)
        keep[order[torch.cumsum(cost[order], 0) <= budget]] = True
        return clone & keep, split & keep

    def reset_opacity(self, params, optimizer) -> None:
        ceiling = _logit(torch.tensor(self.cfg.reset_opacity, device=params["opacity_logits"].device))
        new = torch.minimum(params["opacity_logits"], ceiling)
        self._replace(params, optimizer, "opacity_logits", new, lambda moment: torch.zeros_like(moment))

    # ---- parameter + Adam-moment surgery ----
    @staticmethod
    def _group(optimizer, name: str) -> dict:
        for group in optimizer.param_groups:
            if group.get("name") == name:
                return group
        raise KeyError(f"optimizer has no parameter group named {name!r}")

    def _replace(self, params, optimizer, name: str, value: Tensor, moment_fn) -> None:
        group = self._group(optimizer, name)
        old = group["params"][0]
        new = torch.nn.Parameter(value.contiguous())
        state = optimizer.state.pop(old, None)
        if state is not None:
            for key, moment in state.items():
                if key != "step" and torch.is_tensor(moment) and moment.dim() > 0:
                    state[key] = moment_fn(moment).contiguous()
            optimizer.state[new] = state
        group["params"][0] = new
        params[name] = new

    def _append(self, params, optimizer, rows: dict[str, Tensor]) -> None:
        for name in PARAM_NAMES:
            extra = rows[name]
            self._replace(params, optimizer, name, torch.cat([params[name].detach(), extra]),
                          lambda m, k=extra.shape[0]: torch.cat([m, m.new_zeros((k, *m.shape[1:]))]))

    def _keep(self, params, optimizer, keep: Tensor) -> None:
        for name in PARAM_NAMES:
            self._replace(params, optimizer, name, params[name].detach()[keep], lambda m: m[keep])

