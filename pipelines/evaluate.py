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
