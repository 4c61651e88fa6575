"""Stage `eval`: every metric of SPEC §6 for a trained run, per view and overall, and a report page.

Writes ``WORK/eval/<run>/``::

    metrics.json    psnr, ssim, lpips (test views, foggy photo vs render), psnr_affine (after a least-squares
                    affine colour fit per test view: what exposure and white balance cannot explain),
                    delta_psnr, psnr_std,
                    color_var, depth_var, anchors; with ground truth gt_clean_psnr, gt_clean_ssim,
                    gt_clean_psnr_surfaces, gt_clean_psnr_seen (the surfaces whose true transmission exceeds
                    0.3), gt_depth_absrel, gt_depth_fraction, airlight_err (and for fog,
                    airlight_err_effective: against the veil the photos show, sun included)
    per_view.json   the image metrics of each test view
    report.html     metric table, plots, training curves and an image grid per test view (opens offline)
    plots/  images/ what the report shows
    manifest.json

Definitions (SPEC §6): PSNR on images in [0, 1], capped at ``PSNR_CAP`` dB (an MSE of 0, an image equal to
its reference, scores the cap, so that metrics.json stays plain JSON); SSIM with an 11×11 Gaussian window,
σ = 1.5 (`pipelines.losses.ssim`, equal to skimage's); LPIPS AlexNet v0.1 (`pipelines.metrics.lpips`).
ΔPSNR = max − min of the test views' PSNR, with their std. Colour variance of the clean render Ĵ at each
held-out SfM anchor's pixel across the views that observe it (every 5th track by point id,
`Dataset.anchors("held_out")`, which no loss reads; anchors in ≥ ``min_views`` registered views, every
view, train and test), averaged over RGB and anchors; depth variance of the anchors' pixel depths
back-projected to 3-D, the mean squared distance from their centroid over scene-scale² (scene-scale =
the camera centres' radius around their mean). "At x's pixel" is the pixel that contains the track
element. Ground truth (``--gt`` or ``gt/`` beside the photos, the layout `synth` writes): Ĵ against
gt/clean over the whole image (and, as a diagnostic, over the pixels whose true depth is finite: the
clean colour of the sky cannot be seen through a thick medium; and over the surface pixels whose true
transmittance, averaged over the channels, exceeds ``SEEN_TRANSMISSION``: where the photos still hold the
scene, so that what a model recovers is not mixed with what no photo shows), depth AbsRel over the pixels where the
truth is finite and the render hit something (with the fraction of such pixels), and ‖Â − A‖₂ for models
that report an airlight. In fog, also ‖Â − A_eff‖₂, A_eff the veil the test photos show
(`metrics.groundtruth.effective_airlight`: the least-squares A of the true in-scatter against 1 − t), which
holds the view-independent share of a sun's in-scatter that gt/medium.json's ambient A leaves out.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .common.console import info, warn
from .common.errors import UserError
from .common.stage import StageContext, run_stage
from .common.workspace import default_gt_dir
from .io.encoding import decode, encode

PSNR_CAP = 100.0  # dB: the PSNR of an MSE of 1e-10 and below
SEEN_TRANSMISSION = 0.3  # gt_clean_psnr_seen: the surfaces whose true transmission exceeds this
METRIC_KEYS = ("psnr", "psnr_affine", "ssim", "lpips", "delta_psnr", "psnr_std", "color_var", "depth_var",
               "anchors", "gt_clean_psnr", "gt_clean_ssim", "gt_clean_psnr_surfaces", "gt_clean_psnr_seen",
               "gt_oracle_psnr_surfaces",
               "gt_depth_absrel", "gt_depth_fraction", "airlight_err")


@dataclass
class EvalConfig:
    work: Path
    run_name: str | None = None  # None: the only (or newest finished) train run
    gt: Path | None = None  # None: gt/ beside the input photos when there is one
    lpips: bool = True
    min_views: int = 3  # anchors seen in fewer views are left out of the variances
    backend: str = "auto"
    force: bool = False


@dataclass
class Scores:
    metrics: dict[str, Any]
    per_view: list[dict[str, Any]]
    # per test view name: the images the report shows (float [H, W, 3] or depth [H, W])
    images: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


def psnr_capped(pred: torch.Tensor, target: torch.Tensor) -> float:
    from .metrics import psnr

    return min(psnr(pred, target), PSNR_CAP)


def check_gt(gt_dir: Path, names: list[str]) -> None:
    """A ground-truth folder must hold clean/<stem>.png or depth/<stem>.npy for every test view."""
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise UserError("ground-truth folder not found", gt_dir)
    missing = [n for n in names if not (gt_dir / "clean" / f"{Path(n).stem}.png").is_file()
               and not (gt_dir / "depth" / f"{Path(n).stem}.npy").is_file()]
    if missing:
        raise UserError(f"no ground truth for {len(missing)} of {len(names)} test views (looked for "
                        f"clean/{Path(missing[0]).stem}.png or depth/{Path(missing[0]).stem}.npy); is this the "
                        "gt folder of these photos?", gt_dir)


@torch.no_grad()
def score_run(model, dataset, *, sh_degree: int, backend: str = "auto", test_indices: list[int] | None = None,
              gt_dir: Path | None = None, lpips=None, min_views: int = 3, keep_images: bool = False) -> Scores:
    """One pass over the views: image metrics on the test views, consistency at the SfM anchors, ground
    truth when ``gt_dir`` is given. ``lpips``: a loaded `metrics.lpips.LPIPS`, or None to leave it out."""
    from .losses import ssim
    from .metrics.image import psnr_affine
    from .metrics.consistency import backproject, color_variance, delta_psnr, depth_variance
    from .metrics.groundtruth import (effective_airlight, read_gt_airlight, read_gt_clean, read_gt_depth,
                                      read_gt_kind)
    from .metrics.lpips import MIN_SIDE as LPIPS_MIN_SIDE  # AlexNet's pooling leaves nothing of less
    from .scene.views import camera_from_view

    device = model.device
    test = list(dataset.split("test") if test_indices is None else test_indices)
    # the held-out anchors only (SPEC §6): no loss of any model has read them
    tracks = [dataset.tracks[k] for k in dataset.anchors("held_out")
              if len(dataset.tracks[k].view_indices) >= min_views]
    width = max((len(t.view_indices) for t in tracks), default=0)
    clean_at = torch.zeros(len(tracks), width, 3, dtype=torch.float64)
    points = torch.zeros(len(tracks), width, 3, dtype=torch.float64)
    observed = torch.zeros(len(tracks), width, dtype=torch.bool)
    has_depth = torch.zeros(len(tracks), width, dtype=torch.bool)
    by_view: dict[int, list[tuple[int, int]]] = {}
    for a, track in enumerate(tracks):
        for k, v in enumerate(track.view_indices):
            by_view.setdefault(int(v), []).append((a, k))

    per_view, images, veils = [], {}, []
    # A model that renders single pixels (a NeRF, where a whole image costs seconds) renders only the
    # anchors' pixels of the views that are not test views; they are the same numbers as in its image.
    by_pixel = getattr(model, "render_pixels", None)
    for i in sorted(set(test) | set(by_view)):
        view = dataset.views[i]
        camera = camera_from_view(view, device)
        whole = i in test or by_pixel is None
        if whole:
            render = model.render(camera, sh_degree=sh_degree, backend=backend, components=True)
            # scored as the files store them (SPEC §1a): renders in linear light, encoded as the photos were
            rgb = encode(render.rgb.clamp(0, 1).float().cpu(), dataset.encoding)
            clean = encode(render.clean.clamp(0, 1).float().cpu(), dataset.encoding)
            depth = render.depth[..., 0].float().cpu()
        if i in test:
            photo_linear = torch.from_numpy(np.ascontiguousarray(dataset.images[i])).float()
            photo = encode(photo_linear, dataset.encoding)
            row = {"name": view.name, "psnr": psnr_capped(rgb, photo),
                   "psnr_affine": min(psnr_affine(rgb, photo), PSNR_CAP),
                   "ssim": float(ssim(rgb, photo)) if min(rgb.shape[:2]) >= 11 else None}
            if lpips is not None and min(rgb.shape[:2]) >= LPIPS_MIN_SIDE:
                row["lpips"] = float(lpips(rgb, photo))
            if gt_dir is not None:
                row.update(_gt_view(clean, depth.numpy(), gt_dir, view.name, photo_linear.numpy(), dataset.encoding))
                veil = row.pop("_veil", None)
                if veil is not None:
                    veils.append(veil)
            per_view.append(row)
            if keep_images:
                images[view.name] = {"input": photo.numpy(), "render": rgb.numpy(), "clean": clean.numpy(),
                                     "depth": depth.numpy()}
                if gt_dir is not None:
                    for key, value in (("gt_clean", read_gt_clean(gt_dir, view.name)),
                                       ("gt_depth", read_gt_depth(gt_dir, view.name))):
                        value = gt_at_size(value, *rgb.shape[:2], gt_dir, view.name)
                        if value is not None:
                            images[view.name][key] = value
        if i in by_view:
            slots = by_view[i]
            pixels = torch.tensor(np.array([tracks[a].pixels[k] for a, k in slots]), dtype=torch.float64)
            col = pixels[:, 0].floor().long().clamp(0, int(view.width) - 1)
            row_px = pixels[:, 1].floor().long().clamp(0, int(view.height) - 1)
            if whole:
                z, clean_px = depth.double()[row_px, col], clean.double()[row_px, col]
            else:
                clean_px, z = by_pixel(camera, torch.stack([col, row_px], dim=-1).to(device))
                clean_px, z = encode(clean_px.clamp(0, 1).double().cpu(), dataset.encoding), z.double().cpu()
            rows = torch.tensor([a for a, _ in slots])
            cols = torch.tensor([k for _, k in slots])
            clean_at[rows, cols] = clean_px
            points[rows, cols] = backproject(z, pixels, torch.tensor(np.asarray(view.K)),
                                             torch.tensor(np.asarray(view.cam_from_world)))
            observed[rows, cols] = True
            has_depth[rows, cols] = z > 0  # a pixel that sees nothing has no depth to back-project

    metrics: dict[str, Any] = {"psnr": _mean(per_view, "psnr"), "psnr_affine": _mean(per_view, "psnr_affine"),
                               "ssim": _mean(per_view, "ssim"),
                               "lpips": _mean(per_view, "lpips") if lpips is not None else None}
    if per_view:
        metrics.update(delta_psnr([r["psnr"] for r in per_view]))
    metrics["color_var"] = _finite(color_variance(clean_at, observed, min_views=min_views))
    metrics["depth_var"] = _finite(depth_variance(points, has_depth, float(dataset.scene_radius),
                                                  min_views=min_views))
    metrics["anchors"] = len(tracks)
    if gt_dir is not None:
        for key in ("gt_clean_psnr", "gt_clean_ssim", "gt_clean_psnr_surfaces", "gt_clean_psnr_seen",
                    "gt_oracle_psnr_surfaces", "gt_depth_absrel", "gt_depth_fraction"):
            metrics[key] = _mean(per_view, key)
        truth = read_gt_airlight(gt_dir)
        info_json = model.artifacts().get("medium.json")
        if truth is not None and info_json is not None:
            learned = np.asarray(info_json["airlight"], np.float64)
            metrics["airlight_err"] = float(np.linalg.norm(learned - truth))
            metrics["airlight_err_max"] = float(np.abs(learned - truth).max())
            metrics["airlight"] = [round(float(a), 4) for a in learned]
            metrics["airlight_true"] = [float(a) for a in truth]
            # fog with a sun: the veil the photos show holds the sun's view-independent share too
            effective = effective_airlight(veils) if read_gt_kind(gt_dir) == "fog" else None
            if effective is not None:
                metrics["airlight_effective"] = [round(float(a), 4) for a in effective]
                metrics["airlight_err_effective"] = float(np.linalg.norm(learned - effective))
                metrics["airlight_err_effective_max"] = float(np.abs(learned - effective).max())
    metrics["test_views"] = len(per_view)
    return Scores(metrics=metrics, per_view=per_view, images=images)


def _gt_view(clean: torch.Tensor, depth: np.ndarray, gt_dir: Path, name: str,
             photo: np.ndarray | None = None, encoding: str = "linear") -> dict[str, Any]:
    """One test view's clean render and depth against its ground truth; with the scene's t and S, also the
    oracle: the photo inverted with the true medium, on the same surfaces. ``clean`` and the true clean image
    are compared as stored (encoded with ``encoding``); ``photo`` and t, S are in linear light."""
    from .losses import ssim
    from .metrics.groundtruth import depth_absrel, oracle_clean, read_gt_array, read_gt_clean, read_gt_depth

    out: dict[str, Any] = {}
    height, width = clean.shape[:2]
    truth = gt_at_size(read_gt_clean(gt_dir, name), height, width, gt_dir, name)
    true_depth = gt_at_size(read_gt_depth(gt_dir, name), height, width, gt_dir, name)
    if truth is not None:
        truth_t = torch.from_numpy(truth)
        out["gt_clean_psnr"] = psnr_capped(clean, truth_t)
        out["gt_clean_ssim"] = float(ssim(clean, truth_t)) if min(clean.shape[:2]) >= 11 else None
        if true_depth is not None and np.isfinite(true_depth).any():
            surfaces = torch.from_numpy(np.isfinite(true_depth))
            out["gt_clean_psnr_surfaces"] = psnr_capped(clean[surfaces], truth_t[surfaces])
            trans = gt_at_size(read_gt_array(gt_dir, "transmission", name), height, width, gt_dir, name)
            if trans is not None:  # the surfaces the photos still show: true transmission (channel mean) > 0.3
                seen = surfaces & torch.from_numpy(trans.mean(-1) > SEEN_TRANSMISSION)
                if bool(seen.any()):
                    out["gt_clean_psnr_seen"] = psnr_capped(clean[seen], truth_t[seen])
            inscatter = gt_at_size(read_gt_array(gt_dir, "inscatter", name), height, width, gt_dir, name)
            if photo is not None and trans is not None and inscatter is not None:
                oracle = torch.from_numpy(encode(oracle_clean(photo, trans, inscatter), encoding)).float()
                out["gt_oracle_psnr_surfaces"] = psnr_capped(oracle[surfaces], truth_t[surfaces])
            if trans is not None and (inscatter is not None or photo is not None):  # for the effective airlight
                out["_veil"] = (inscatter if inscatter is not None else photo - decode(truth, encoding) * trans, trans)
    if true_depth is not None:
        absrel, fraction = depth_absrel(depth, true_depth, depth > 0)
        out["gt_depth_absrel"], out["gt_depth_fraction"] = absrel, fraction
    return out


def gt_at_size(value: np.ndarray | None, height: int, width: int, gt_dir: Path, name: str) -> np.ndarray | None:
    """Ground truth at the render's size. A run trained with ``--downscale s`` renders (W // s) × (H // s):
    the clean image is shrunk as the photos were (area averaging), the depth by s × s blocks (their mean,
    or inf where any of the block sees nothing). Any other mismatch is a UserError."""
    if value is None or tuple(value.shape[:2]) == (height, width):
        return value
    import cv2

    factor = value.shape[1] // width
    if factor < 2 or value.shape[1] // factor != width or value.shape[0] // factor != height:
        raise UserError(f"ground truth of {name} is {value.shape[1]}×{value.shape[0]}, the render {width}×{height}: "
                        "ground truth scores only a calibration that imported the scene's own model "
                        "(calibrate --colmap)", gt_dir)
    if value.ndim == 3:
        return cv2.resize(value, (width, height), interpolation=cv2.INTER_AREA)
    blocks = value[:height * factor, :width * factor].reshape(height, factor, width, factor)
    return blocks.mean(axis=(1, 3)).astype(np.float32)  # a block with an inf stays inf


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(values)) if values else None


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


# ---------------------------------------------------------------- the stage

def run(cfg: EvalConfig) -> Path:
    from dataclasses import replace

    from .train.config import training_device
    from .train.runs import find_run, run_checkpoint

    work = Path(cfg.work)
    run_dir = find_run(work, cfg.run_name)
    gt, gt_note = (Path(cfg.gt), None) if cfg.gt is not None else default_gt_dir(work)
    if gt_note:
        info(f"eval: {gt_note}")
    cfg = replace(cfg, run_name=run_dir.name, gt=gt)
    if cfg.min_views < 2:
        raise UserError(f"--min-views must be at least 2, got {cfg.min_views}")
    if gt is not None and not gt.is_dir():
        raise UserError("ground-truth folder not found", gt)
    device = training_device(cfg.backend)
    inputs = {"checkpoint": run_checkpoint(run_dir), "sparse": work / "calibrate" / "sparse",
              "images": work / "calibrate" / "images", "gt": gt}

    def body(ctx: StageContext) -> None:
        _evaluate(cfg, run_dir, device, ctx, gt_note)

    return run_stage(work / "eval" / cfg.run_name, "eval", inputs, cfg, body, force=cfg.force)


def _load_lpips(wanted: bool) -> tuple[Any, str | None]:
    """(the LPIPS network or None, why it is missing)."""
    if not wanted:
        return None, "turned off (--no-lpips)"
    from .metrics import lpips as lp

    try:
        return lp.LPIPS.load(), None
    except UserError as exc:
        warn(f"LPIPS left out: {exc}")
        return None, f"weights not found; {lp.HOW_TO_GET}"


def _evaluate(cfg: EvalConfig, run_dir: Path, device: torch.device, ctx: StageContext,
              gt_note: str | None = None) -> None:
    from .io import maps
    from .io.report import write_report
    from .train.config import sh_degree_at
    from .train.runs import METRICS, load_run

    model, dataset, tcfg, step = load_run(run_dir, device)
    if cfg.gt is not None:
        check_gt(cfg.gt, [dataset.views[i].name for i in dataset.split("test")])
    degree = sh_degree_at(step, tcfg.sh_degree_interval, tcfg.max_sh_degree)
    net, lpips_note = _load_lpips(cfg.lpips)
    with ctx.timed("score"):
        scores = score_run(model, dataset, sh_degree=degree, backend=cfg.backend, gt_dir=cfg.gt, lpips=net,
                           min_views=cfg.min_views, keep_images=True)
    metrics = {"run": cfg.run_name, "model": tcfg.model, "step": step, **scores.metrics}
    if lpips_note:
        metrics["lpips_note"] = lpips_note
    if gt_note:
        metrics["gt_note"] = gt_note
    out = ctx.staging
    from .common import atomic

    atomic.write_json(out / "metrics.json", metrics)
    atomic.write_json(out / "per_view.json", scores.per_view)

    lo, hi = dataset.depth_range(dataset.split("test"))
    grids = []
    for name, shown in scores.images.items():
        stem, cells = Path(name).stem, []
        for label, image in shown.items():
            rel = f"images/{stem}_{label}.png"
            if image.ndim == 2:  # a depth map
                image = maps.colorize_depth(np.where(np.isfinite(image), image, 0.0), lo, hi)[0]
            maps.write_png(out / rel, image)
            cells.append((label.replace("_", " "), rel))
        grids.append({"name": name, "images": cells})
    curves = _read_curves(run_dir / METRICS)
    shown_metrics = {k: metrics.get(k) for k in METRIC_KEYS if k in metrics}
    if lpips_note:
        shown_metrics["lpips_note"] = lpips_note
    notes = [f"run {cfg.run_name} ({tcfg.model}), step {step}, {len(scores.per_view)} test views, "
             f"{dataset.views[0].width}×{dataset.views[0].height}",
             f"ground truth: {cfg.gt}" if cfg.gt else (gt_note or "no ground truth (--gt DIR for synthetic scenes)")]
    report = write_report(out, title=f"scatter-recon eval: {cfg.run_name}", metrics=shown_metrics,
                          per_view=scores.per_view, curves=curves, grids=grids, notes=notes)
    ctx.outputs.update({"metrics": "metrics.json", "per_view": "per_view.json", "report": report.name})
    ctx.extra.update({"run": cfg.run_name, "step": step, "gt": str(cfg.gt) if cfg.gt else None,
                      "psnr_cap_db": PSNR_CAP})
    summary = ", ".join(f"{k} {_short(metrics.get(k))}" for k in ("psnr", "ssim", "lpips", "delta_psnr",
                                                                    "color_var", "depth_var")
                        if metrics.get(k) is not None)
    info(f"eval: {cfg.run_name}: {summary}")
    info(f"eval: metrics.json, per_view.json, report.html → {Path(cfg.work) / 'eval' / cfg.run_name}")


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _read_curves(path: Path) -> list[dict[str, Any]]:
    rows = []
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return rows


def compare(work: Path, runs: list[str], **options) -> Path:
    """Evaluate each run (skipped when up to date) and write WORK/eval/compare.{md,json}; returns the .md."""
    from .common import atomic
    from .io.report import compare_table

    if len(runs) < 2:
        raise UserError(f"--compare needs at least two runs, got {len(runs)}")
    work = Path(work)
    table = {}
    for name in runs:
        stage = run(EvalConfig(work=work, run_name=name, **options))
        table[name] = json.loads((stage / "metrics.json").read_text(encoding="utf-8"))
    markdown, columns, rows = compare_table(table)
    atomic.write_text(work / "eval" / "compare.md", markdown)
    atomic.write_json(work / "eval" / "compare.json", {"runs": runs, "columns": columns, "rows": rows,
                                                        "metrics": table})
    return work / "eval" / "compare.md"
