"""`--model full` (the method, SPEC §3-4): `hybrid` plus the consistency terms.

    L = L_photo + λ_HL L_HL + λ_MF L_MF + λ_FR L_FR + λ_MV L_MV   (+ the medium's TV prior, as in `hybrid`)

The terms themselves are pure functions in `pipelines.losses`; this module gathers the tensors they need
from one training render and keeps what the other views contribute.

- Anchors are the SfM points seen by ≥ 2 *training* views (held-out test and validation photos never enter
  a loss), at the exact pixel of each track element, less the held-out anchors of SPEC §6 (every 5th track
  by point id, `Dataset.anchors`), which only the consistency metrics read.
- L_HL (`losses.hazelines.haze_line_loss`; ``--hl-form paper``: `haze_line_loss_paper`). Each step's batch
  is the rendered view's anchors (at most ``hl_batch``, drawn at random): for the rendered view, Ĵ_v is
  bilinearly read from the render and τ_v, S_v from this view's medium evaluation (so both carry
  gradients); **the views of the anchor that were not rendered this step use the values cached from their
  own last render** (detached; entries of views not rendered yet are left out). The cache is refreshed for
  every anchor of the rendered view after the term is built. The shared colour is the least-squares point
  J* of the anchor's haze lines (the paper's form: the mean of the views' Ĵ); the rendered view's medium is
  moved so that J* explains its photo, and its clean render is pulled onto J*.
- L_MF (`losses.microflake.microflake_consistency`). ``mf_points`` points per step, each at a random
  fraction of the rendered depth D along a random hit pixel of the rendered view (so in front of its
  surface). Another training view counts if the point projects into it in front of its surface, tested
  against a min-pooled copy of that view's depth from its last render (cached, ~``depth_cache_px`` cells
  on the long side; pixels that hit nothing count as infinitely deep). Points seen so in ≥ 2 views give
  the variance over those views of L_s(x, ω_o,v) = ρ (L_amb + E f_p(ω_l → ω_o,v | S)).
- L_FR (`losses.frequency.frequency_loss`) on Î_surf and Î_vol of the render.
- L_MV (`losses.depth.anchor_depth_loss`): the rendered depth at every anchor pixel of the rendered view
  against the anchor's depth in that view, a Huber penalty on the relative error.

The training render adds [τc, c] to hybrid's [c', τ̄] channels, so C is computed exactly as in `hybrid`:
with every λ = 0 a `full` run is `hybrid` bit for bit. The caches and the term sampler's generator are in
the checkpoint, so a resumed run continues exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..losses.frequency import frequency_loss
from ..losses.depth import anchor_depth_loss
from ..losses.hazelines import haze_line_loss, haze_line_loss_paper
from ..losses.microflake import microflake_consistency
from ..metrics.consistency import backproject
from ..raster import Camera
from ..raster.sampling import bilinear_taps, gather_taps
from ..scene.views import camera_from_view
from .base import ModelSpec, Render, option
from .hybrid import HybridModel, HybridOptions, build_hybrid

HL_FORMS = ("least-squares", "paper")


@dataclass(frozen=True)
class FullOptions(HybridOptions):
    """`hybrid`'s options, and the terms of `full` and how each step samples them (all recorded in the train
    manifest)."""

    haze_lines: bool = option(True, "--no-hl", "Without the haze-lines colour consistency (ablation).",
                              sets=False)  # off: not computed, not logged
    microflake: bool = option(True, "--no-mf", "Without the microflake scattering consistency (ablation).",
                              sets=False)
    frequency: bool = option(True, "--no-fr", "Without the frequency-aware decoupling (ablation).", sets=False)
    lambda_hl: float = option(1.0, "--lambda-hl", "Weight of L_HL.")  # SPEC §3
    lambda_mf: float = option(0.5, "--lambda-mf", "Weight of L_MF.")
    lambda_fr: float = option(0.1, "--lambda-fr", "Weight of L_FR.")
    multiview: bool = option(True, "--no-mv", "Without the multi-view depth consistency at the anchors "
                             "(ablation).", sets=False)
    lambda_mv: float = option(0.1, "--lambda-mv", "Weight of L_MV.")
    hl_form: str = option("least-squares", "--hl-form", "L_HL as SPEC §3 gives it (the least-squares shared "
                          "colour J* and a pull of each view's clean render onto it), or the paper's literal "
                          "form (the mean clean colour, haze-line residual only).",
                          choices=HL_FORMS)
    hl_batch: int = option(128, "--hl-batch", "Haze-line anchors of the rendered view per step.")
    mf_points: int = option(128, "--mf-points", "Medium points per step for L_MF.")
    fr_cutoff: float = option(0.05, "--fr-cutoff", "L_FR's radial cutoff, cycles per pixel.")
    depth_cache_px: int = 64  # cached depth of each view: about this many cells on its long side

    def check(self) -> None:
        super().check()
        if self.hl_form not in HL_FORMS:
            raise ValueError(f"--hl-form must be one of {', '.join(HL_FORMS)}, got {self.hl_form!r}")
        for name in ("lambda_hl", "lambda_mf", "lambda_fr", "lambda_mv"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be ≥ 0, got {getattr(self, name)}")
        for name in ("hl_batch", "mf_points", "depth_cache_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"consistency {name} must be at least 1, got {getattr(self, name)}")
        if not 0 < self.fr_cutoff < 0.5 * 2 ** 0.5:
            raise ValueError(f"--fr-cutoff must be in (0, 0.707) cycles per pixel, got {self.fr_cutoff}")

    @property
    def enabled(self) -> dict[str, bool]:
        return {"hl": self.haze_lines, "mf": self.microflake, "fr": self.frequency, "mv": self.multiview}


class _Anchors:
    """SfM track elements of the training views at the training anchors (every track but the held-out ones),
    with the cache of each element's last render."""

    def __init__(self, dataset, train_views: list[int], device: torch.device):
        train = set(int(v) for v in train_views)
        xyz, track_of, view_of, pixels = [], [], [], []
        self.tracks = []  # the dataset's track index of each anchor
        for index in dataset.anchors("train"):  # the held-out anchors (SPEC §6) never enter a loss
            track = dataset.tracks[index]
            keep = [k for k, v in enumerate(track.view_indices) if int(v) in train]
            if len(keep) < 2:
                continue
            t = len(xyz)
            self.tracks.append(int(index))
            xyz.append(np.asarray(track.xyz, np.float64))
            for k in keep:
                track_of.append(t)
                view_of.append(int(track.view_indices[k]))
                pixels.append(np.asarray(track.pixels[k], np.float64))
        n = len(track_of)
        self.xyz = torch.tensor(np.array(xyz).reshape(-1, 3), dtype=torch.float32, device=device)  # [T, 3]
        self.track = torch.tensor(track_of, dtype=torch.int64, device=device)  # [E]
        self.view = torch.tensor(view_of, dtype=torch.int64, device=device)  # [E]
        self.pixels = torch.tensor(np.array(pixels).reshape(-1, 2), dtype=torch.float32, device=device)  # [E, 2]
        # [T, L] element ids of each track (−1 pads): the batch gathers its anchors' other views from here
        counts = torch.bincount(self.track, minlength=len(xyz)) if n else torch.zeros(0, dtype=torch.int64)
        width = int(counts.max()) if n else 0
        table = torch.full((len(xyz), width), -1, dtype=torch.int64, device=device)
        order = torch.argsort(self.track, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(n, device=device) - starts.to(device)[self.track[order]]
        table[self.track[order], slot] = order
        self.table = table
        self.by_view = {v: (self.view == v).nonzero().flatten() for v in sorted(train)}
        # fixed per view, so built once: the bilinear taps of its elements' pixels, the rows of their tracks
        # ([e, L] element ids) and which entry of each row is the view's own element
        self.taps = {v: bilinear_taps(self.pixels[e], dataset.views[v].height, dataset.views[v].width)
                     for v, e in self.by_view.items()}
        # each element's view-space depth z_v(x) (L_MV's target), fixed
        self.depth = torch.zeros(n, dtype=torch.float32, device=device)
        for v, e in self.by_view.items():
            if len(e):
                m = torch.tensor(np.asarray(dataset.views[v].cam_from_world, np.float64)[2], dtype=torch.float32,
                                 device=device)
                self.depth[e] = self.xyz[self.track[e]] @ m[:3] + m[3]
        self.rows = {v: table[self.track[e]] for v, e in self.by_view.items()}
        self.own = {v: self.rows[v] == e[:, None] for v, e in self.by_view.items()}
        observed = torch.zeros(n, 3, dtype=torch.float32, device=device)  # I_v(x), read once from the photos
        for v, e in self.by_view.items():
            if len(e):
                image = torch.from_numpy(np.ascontiguousarray(dataset.images[v])).to(device)
                observed[e] = gather_taps(image, *self.taps[v])
        self.lattice: dict[int, Tensor] = {}  # anchors' frustum-lattice coordinates per view, on first use
        # per element, one row so that a batch is one gather: I (3, fixed), then the cache of the element's
        # last render: Ĵ (3), τ (3), S (3), and 1 once it was rendered
        self.values = torch.cat([observed, torch.zeros(n, 10, device=device)], dim=1)  # [E, 13]

    @property
    def cached(self) -> Tensor:  # [E] bool
        return self.values[:, 12] > 0

    def __len__(self) -> int:
        return int(self.track.shape[0])


class _DepthCache:
    """A min-pooled depth map of each training view from its last render (∞ where nothing was hit)."""

    def __init__(self, dataset, train_views: list[int], cell_target: int, device: torch.device):
        self.views = [int(v) for v in train_views]
        self.slot = {v: k for k, v in enumerate(self.views)}
        cams = [camera_from_view(dataset.views[v], device) for v in self.views]
        self.viewmats = torch.stack([c.viewmat for c in cams])  # [V, 4, 4]
        self.Ks = torch.stack([c.K for c in cams])  # [V, 3, 3]
        self.centers = torch.stack([c.center for c in cams])  # [V, 3]
        sizes = [(int(c.height), int(c.width)) for c in cams]
        self.stride = [max(1, -(-max(h, w) // cell_target)) for h, w in sizes]
        cells = [(-(-h // s), -(-w // s)) for (h, w), s in zip(sizes, self.stride)]
        self.sizes = torch.tensor(sizes, device=device)  # [V, 2] (H, W)
        self.cells = torch.tensor(cells, device=device)  # [V, 2]
        self.strides = torch.tensor(self.stride, dtype=torch.float32, device=device)  # [V]
        hc, wc = max(c[0] for c in cells), max(c[1] for c in cells)
        self.depth = torch.full((len(self.views), hc, wc), float("inf"), device=device)  # [V, hc, wc]
        self.cached = torch.zeros(len(self.views), dtype=torch.bool, device=device)

    def store(self, view: int, depth: Tensor) -> None:  # depth [H, W, 1], 0 where nothing was hit
        k = self.slot[view]
        d = depth.detach()[..., 0].float()
        d = torch.where(d > 0, d, torch.full_like(d, float("inf")))
        s = self.stride[k]
        pooled = -torch.nn.functional.max_pool2d(-d[None, None], kernel_size=s, stride=s, ceil_mode=True)[0, 0]
        self.depth[k] = float("inf")
        self.depth[k, :pooled.shape[0], :pooled.shape[1]] = pooled
        self.cached[k] = True

    def in_front(self, points: Tensor) -> Tensor:  # [P, 3] world -> [P, V] bool
        """Whether each point projects into each cached view in front of that view's surface."""
        local = torch.einsum("vij,pj->pvi", self.viewmats[:, :3, :3], points) + self.viewmats[:, :3, 3]
        z = local[..., 2]
        zs = z.clamp_min(1e-6)
        u = self.Ks[:, 0, 0] * local[..., 0] / zs + self.Ks[:, 0, 2]
        v = self.Ks[:, 1, 1] * local[..., 1] / zs + self.Ks[:, 1, 2]
        h, w = self.sizes[:, 0].float(), self.sizes[:, 1].float()
        inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        iu = (u.clamp(0, None) / self.strides).long().clamp(max=self.cells[:, 1] - 1)
        iv = (v.clamp(0, None) / self.strides).long().clamp(max=self.cells[:, 0] - 1)
        slots = torch.arange(len(self.views), device=points.device).expand_as(iu)
        surface = self.depth[slots, iv, iu]
        return inside & (z < surface) & self.cached


class FullModel(HybridModel):
    name = "full"

    def __init__(self, params, extent, lrs, medium, config: FullOptions, init, seed: int = 0, reach: float = 0.0):
        super().__init__(params, extent, lrs, medium, config, init, reach=reach)
        self.consistency = config
        self.generator = torch.Generator().manual_seed(int(seed) + 2)  # the terms' own draws, not the loop's
        self._slot_base: int | None = None  # steps of several views: one draw of ``generator`` per step
        self._draws = self.generator  # what the terms draw from (a per-slot stream in such steps)
        self._deferred: list | None = None  # cache writes held back to the end of a several-view step
        self.anchors: _Anchors | None = None
        self.depths: _DepthCache | None = None
        self.cameras: dict[int, Camera] = {}

    def attach(self, dataset, train_views: list[int]) -> None:
        device = self.medium.params["grid"].device
        cfg = self.consistency
        self.cameras = {int(v): camera_from_view(dataset.views[v], device) for v in train_views}
        super().attach(dataset, train_views)  # the per-view appearance, with --appearance affine
        if cfg.haze_lines or cfg.multiview:
            self.anchors = _Anchors(dataset, train_views, device)
        if cfg.microflake:
            self.depths = _DepthCache(dataset, train_views, cfg.depth_cache_px, device)

    def begin_batch(self, size: int) -> None:
        # one draw per step from the checkpointed generator, then a stream per slot seeded from it
        self._slot_base = int(torch.randint(0, 2**62, (1,), generator=self.generator))
        # every view of the step reads the caches as they were when the step began (whichever rank renders
        # it); the views' writes land together at end_batch
        self._deferred = []

    def begin_view(self, slot: int) -> None:
        self._draws = torch.Generator().manual_seed(self._slot_base + 7919 * int(slot))

    def end_batch(self) -> None:
        writes, self._deferred = self._deferred or [], None
        for write in writes:
            write()
        self._draws = self.generator

    def shared_buffers(self) -> list[Tensor]:
        """The caches the terms write per view (haze-line anchors, depths), merged over ranks after a step."""
        out = []
        if self.anchors is not None:
            out.append(self.anchors.values)
        if self.depths is not None:
            out += [self.depths.depth, self.depths.cached]
        return out

    def _write(self, fn) -> None:
        if self._deferred is None:
            fn()
        else:
            self._deferred.append(fn)

    def render(self, camera: Camera, *, sh_degree: int, backend: str = "auto", components: bool = False) -> Render:
        if components:
            return self._render(camera, sh_degree, backend, "components")
        cfg = self.consistency
        return self._render(camera, sh_degree, backend, "terms" if cfg.haze_lines or cfg.frequency else "train")

    def regularizers(self, render: Render, view: int) -> dict[str, tuple[float, Tensor]]:
        terms = super().regularizers(render, view)
        cfg = self.consistency
        if (cfg.haze_lines or cfg.microflake or cfg.multiview) and view not in self.cameras:
            raise RuntimeError(f"view {view} is not a training view of this model (attach() first)")
        if cfg.haze_lines:
            terms["hl"] = (cfg.lambda_hl, self._haze_lines(render, view))
        if cfg.microflake:
            terms["mf"] = (cfg.lambda_mf, self._microflake(render, view))
        if cfg.frequency:
            terms["fr"] = (cfg.lambda_fr, frequency_loss(render.surface, render.medium, cfg.fr_cutoff))
        if cfg.multiview:
            terms["mv"] = (cfg.lambda_mv, self._multiview(render, view))
        return terms

    def _haze_lines(self, render: Render, view: int) -> Tensor:
        a = self.anchors
        elems = a.by_view.get(view)
        if elems is None or len(elems) == 0:
            return render.clean.sum() * 0
        clean_now = gather_taps(render.clean, *a.taps[view])  # [e, 3]
        medium_view = render.medium_view
        with self.medium_autocast():
            if hasattr(medium_view, "lattice_coords"):  # frustum lattice: the anchors' coordinates are fixed
                if view not in a.lattice:
                    a.lattice[view] = medium_view.lattice_coords(a.xyz[a.track[elems]])
                med = medium_view.read(a.lattice[view])
            else:
                med = medium_view.lookup(a.xyz[a.track[elems]])
        now = torch.cat([clean_now, med.trans_direct.float(), med.scatter.float()], dim=-1)  # [e, 9]
        batch = torch.arange(len(elems), device=elems.device)
        if len(elems) > self.consistency.hl_batch:
            batch = torch.randperm(len(elems), generator=self._draws)[:self.consistency.hl_batch].to(elems.device)
        rows, current = a.rows[view][batch], a.own[view][batch]  # [B, L]
        b, width = rows.shape
        stored = a.values.index_select(0, rows.clamp_min(0).flatten()).view(b, width, 13)
        valid = (rows >= 0) & ((stored[..., 12] > 0) | current)
        merged = torch.where(current[..., None], now[batch][:, None, :], stored[..., 3:12])
        form = haze_line_loss if self.consistency.hl_form == "least-squares" else haze_line_loss_paper
        loss = form(stored[..., 0:3], merged[..., 0:3], merged[..., 3:6], merged[..., 6:9], valid)
        # refresh the cache after the term is built (the gather above copied what it read)
        fresh = now.detach()

        def write():
            a.values[elems, 3:12] = fresh
            a.values[elems, 12] = 1.0

        self._write(write)
        return loss

    def _multiview(self, render: Render, view: int) -> Tensor:
        elems = self.anchors.by_view[view]  # every training view has an entry (regularizers checked the view)
        return anchor_depth_loss(render.depth, self.anchors.pixels[elems], self.anchors.depth[elems])

    def _microflake(self, render: Render, view: int) -> Tensor:
        cache, camera = self.depths, self.cameras[view]
        depth = render.depth.detach()[..., 0]
        field = self.medium
        g = self._draws
        count = self.consistency.mf_points
        h, w = depth.shape
        # uniform pixels and a uniform fraction of the depth there; pixels that hit nothing (no surface to
        # be in front of) drop out below, so the batch holds about count × the hit fraction points
        draws = torch.rand(count, 3, generator=g).to(depth.device)
        u, v = draws[:, 0] * w, draws[:, 1] * h
        surface = depth[v.long().clamp(max=h - 1), u.long().clamp(max=w - 1)]
        points = backproject(draws[:, 2] * surface, torch.stack([u, v], dim=-1), camera.K, camera.viewmat)
        seen = cache.in_front(points)  # [P, V]
        seen[:, cache.slot[view]] = True  # in front of the rendered surface by construction
        seen &= (surface > 0)[:, None]
        omega_out = cache.centers[None] - points[:, None]  # [P, V, 3] toward each camera
        omega_out = omega_out / omega_out.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        radiance = field.radiance(points, omega_out)  # [P, V, 3]
        loss = microflake_consistency(radiance, seen)
        depth_now = render.depth.detach()
        self._write(lambda: cache.store(view, depth_now))
        return loss

    # ---- checkpoints ----
    def state_dict(self) -> dict:
        state = super().state_dict()
        extra = {"generator": self.generator.get_state()}
        if self.anchors is not None:
            a = self.anchors
            extra["anchors"] = {"count": len(a), "values": a.values.clone()}
        if self.depths is not None:
            extra["depths"] = {"depth": self.depths.depth.clone(), "cached": self.depths.cached.clone()}
        state["consistency"] = extra
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        extra = state.get("consistency")
        if extra is None:
            return
        self.generator.set_state(extra["generator"])
        if self.anchors is not None and "anchors" in extra:
            a, saved = self.anchors, extra["anchors"]
            if int(saved["count"]) != len(a):
                raise ValueError(f"checkpoint has {saved['count']} haze-line anchors, this dataset {len(a)}")
            a.values = saved["values"].to(a.track.device).clone()
        if self.depths is not None and "depths" in extra:
            d = extra["depths"]
            if tuple(d["depth"].shape) != tuple(self.depths.depth.shape):
                raise ValueError("checkpoint's depth cache does not match these views")
            self.depths.depth = d["depth"].to(self.depths.depth.device).clone()
            self.depths.cached = d["cached"].to(self.depths.depth.device).clone()


def build_full(init, dataset, cfg) -> FullModel:
    return build_hybrid(init, dataset, cfg, model_class=FullModel, seed=cfg.seed)


SPEC = ModelSpec(name="full", summary="the method: hybrid plus the consistency terms of SPEC §3", build=build_full,
                 options=FullOptions, has_medium=True)
