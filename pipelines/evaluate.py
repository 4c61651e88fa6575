"""Scoring trained models (the `eval` stage of issue #9 builds on this).

`ground_truth_scores` renders the test views of a run with every component and compares them with a
synthetic scene's ground truth: the clean render Ĵ against gt/clean (whole image; a model without a
medium is scored with its plain render, which is its only picture of the scene) and, as a diagnostic,
over the pixels whose true depth is finite (the surfaces: the clean colour of the sky is not observable
through a thick medium, and dominates the whole-image score underwater), depth AbsRel over the
pixels where the truth is finite and the render hit something, and the airlight error ‖Â − A‖₂ for
models that report an airlight (``medium.json``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from .metrics import psnr
from .metrics.groundtruth import depth_absrel, read_gt_airlight, read_gt_clean, read_gt_depth
from .model.registry import camera_from_view


@torch.no_grad()
def ground_truth_scores(model, dataset, gt_dir: Path, indices: list[int], *, sh_degree: int,
                        backend: str = "auto") -> dict[str, Any]:
    device = next(iter(model.gaussians.values())).device
    clean_psnrs, surface_psnrs, absrels, fractions, test_psnrs = [], [], [], [], []
    for i in indices:
        view = dataset.views[i]
        render = model.render(camera_from_view(view, device), sh_degree=sh_degree, backend=backend, components=True)
        image = torch.from_numpy(np.ascontiguousarray(dataset.images[i])).to(device)
        test_psnrs.append(psnr(render.rgb.clamp(0, 1), image))
        clean_render = render.clean.clamp(0, 1).cpu()
        clean = read_gt_clean(gt_dir, view.name)
        if clean is not None:
            clean = torch.from_numpy(clean)
            clean_psnrs.append(psnr(clean_render, clean))
        depth = read_gt_depth(gt_dir, view.name)
        if clean is not None and depth is not None and np.isfinite(depth).any():
            surfaces = torch.from_numpy(np.isfinite(depth))
            surface_psnrs.append(psnr(clean_render[surfaces], clean[surfaces]))
        if depth is not None:
            rendered_depth = render.depth[..., 0].cpu().numpy()
            absrel, fraction = depth_absrel(rendered_depth, depth, rendered_depth > 0)
            if absrel is not None:
                absrels.append(absrel)
            fractions.append(fraction)
    scores: dict[str, Any] = {
        "test_psnr": float(np.mean(test_psnrs)) if test_psnrs else None,
        "gt_clean_psnr": float(np.mean(clean_psnrs)) if clean_psnrs else None,
        "gt_clean_psnr_surfaces": float(np.mean(surface_psnrs)) if surface_psnrs else None,
        "gt_depth_absrel": float(np.mean(absrels)) if absrels else None,
        "gt_depth_fraction": float(np.mean(fractions)) if fractions else None,
        "views": len(indices),
    }
    truth = read_gt_airlight(gt_dir)
    info = model.artifacts().get("medium.json")
    if truth is not None and info is not None:
        learned = np.asarray(info["airlight"], np.float64)
        scores["airlight"] = [round(float(a), 4) for a in learned]
        scores["airlight_true"] = [float(a) for a in truth]
        scores["airlight_err"] = float(np.linalg.norm(learned - truth))
        scores["airlight_err_max"] = float(np.abs(learned - truth).max())
    return scores


@torch.no_grad()
def consistency_scores(model, dataset, test_indices: list[int], *, sh_degree: int, backend: str = "auto",
                       min_views: int = 3) -> dict[str, Any]:
    """The cross-view consistency metrics of SPEC §6:

    - ΔPSNR = max − min of the test views' PSNR (and their std);
    - colour variance of the clean render Ĵ_v at each SfM anchor's pixel across the views that observe it
      (anchors with ≥ ``min_views``, every registered view), averaged over RGB and anchors;
    - depth variance: D_v at the same pixels back-projected to 3-D, the mean squared distance from the
      anchor's centroid, over scene-scale² (scene-scale = the camera centres' radius around their mean).

    "At x's pixel" is the pixel that contains the track element (no interpolation across silhouettes).
    """
    from .metrics.consistency import backproject, color_variance, delta_psnr, depth_variance

    device = next(iter(model.gaussians.values())).device
    tracks = [t for t in dataset.tracks if len(t.view_indices) >= min_views]
    width = max((len(t.view_indices) for t in tracks), default=0)
    clean = torch.zeros(len(tracks), width, 3, dtype=torch.float64)
    points = torch.zeros(len(tracks), width, 3, dtype=torch.float64)
    valid = torch.zeros(len(tracks), width, dtype=torch.bool)
    has_depth = torch.zeros(len(tracks), width, dtype=torch.bool)
    by_view: dict[int, list[tuple[int, int]]] = {}
    for a, track in enumerate(tracks):
        for k, v in enumerate(track.view_indices):
            by_view.setdefault(int(v), []).append((a, k))
    psnrs = []
    for i in range(len(dataset.views)):
        if i not in by_view and i not in test_indices:
            continue
        view = dataset.views[i]
        render = model.render(camera_from_view(view, device), sh_degree=sh_degree, backend=backend, components=True)
        if i in test_indices:
            image = torch.from_numpy(np.ascontiguousarray(dataset.images[i])).to(device)
            psnrs.append(psnr(render.rgb.clamp(0, 1), image))
        if i not in by_view:
            continue
        slots = by_view[i]
        pixels = torch.tensor(np.array([tracks[a].pixels[k] for a, k in slots]), dtype=torch.float64)
        col = pixels[:, 0].floor().long().clamp(0, int(view.width) - 1)
        row = pixels[:, 1].floor().long().clamp(0, int(view.height) - 1)
        depth = render.depth[..., 0].double().cpu()[row, col]
        rows = torch.tensor([a for a, _ in slots])
        cols = torch.tensor([k for _, k in slots])
        clean[rows, cols] = render.clean.clamp(0, 1).double().cpu()[row, col]
        hit = depth > 0  # a pixel that sees nothing has no depth to back-project
        world = backproject(depth, pixels, torch.tensor(np.asarray(view.K)),
                            torch.tensor(np.asarray(view.cam_from_world)))
        points[rows, cols] = world
        valid[rows, cols] = True
        has_depth[rows, cols] = hit
    scores = {"color_variance": color_variance(clean, valid, min_views=min_views),
              "depth_variance": depth_variance(points, has_depth, float(dataset.scene_radius),
                                               min_views=min_views),
              "consistency_anchors": len(tracks)}
    if psnrs:
        scores.update(delta_psnr(psnrs))
    return scores
