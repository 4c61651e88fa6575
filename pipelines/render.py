"""Stage `render`: every image a trained run can make, a video along a smooth path, the Gaussians, the medium.

Writes ``WORK/render/<run>/``::

    <split>/rgb/<name>.png           what the camera sees (with the medium)
    <split>/clean/<name>.png         Ĵ, the medium removed
    <split>/medium/<name>.png        Î_vol, the light the medium adds (black for a model without one)
                                     (rgb, clean, medium: rendered in linear light, encoded as the photos are)
    <split>/depth/<name>.npy         float32 z-depth (expected depth of what the ray hits), 0 where nothing is
    <split>/depth/<name>.png         the same as uint16, depth × ``depth_png_scale`` (in the manifest)
    <split>/depth_color/<name>.png   colour-mapped depth (one range for the whole split, in the manifest)
    <split>/transmission/<name>.npy  float32 [H, W, 3] transmission of the direct signal (1 in clear air)
    <split>/alpha/<name>.png         accumulated opacity of the Gaussians
    video.mp4                        rgb | clean side by side along ``--path`` (orbit or interp)
    point_cloud.ply                  the Gaussians, standard 3DGS layout (models with Gaussians); with a
                                     medium, its colours are the clean scene's (what SuperSplat shows);
                                     colours encoded as the photos were (SPEC §1a), as viewers expect
    cameras.json                     the cameras in the 3DGS reference layout (models with Gaussians)
    clean_scene.json                 with a medium: how to show point_cloud.ply clean elsewhere (background)
    transforms.json                  ``--format nerfstudio``: the calibrated cameras in nerfstudio's layout
                                     (OpenGL axes, per-frame intrinsics, file paths to calibrate/images/,
                                     ply_file_path, the held-out split), for nerfstudio and gsplat tools
    points3D.ply                     ``--format nerfstudio``: the Gaussians' centres and degree-0 colours as
                                     a plain coloured point cloud (transforms.json's ply_file_path)
    medium.npz                       the medium on a regular grid over its box, and its lights
    manifest.json

``<name>`` is the image's name from calibrate without its extension. The rendering rate printed and
recorded is that of the renders alone (files are written after the clock stops).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .common.console import info, progress
from .common.errors import UserError
from .common.stage import StageContext, run_stage

SPLITS = ("test", "train", "all")
PATHS = ("orbit", "interp", "none")
FORMATS = ("3dgs", "nerfstudio")  # 3dgs: the PLY and cameras.json; nerfstudio: also transforms.json


@dataclass
class RenderConfig:
    work: Path
    run_name: str | None = None  # None: the only (or newest finished) train run
    split: str = "test"
    path: str = "orbit"  # the video's camera path, or "none" for no video
    frames: int = 120  # frames of the video
    fps: float = 30.0
    medium_resolution: int = 64  # nodes per axis of medium.npz
    backend: str = "auto"
    force: bool = False
    export_format: str = "3dgs"


def _check(cfg: RenderConfig) -> None:
    if cfg.split not in SPLITS:
        raise UserError(f"--split must be one of {', '.join(SPLITS)}, got {cfg.split!r}")
    if cfg.path not in PATHS:
        raise UserError(f"--path must be one of {', '.join(PATHS)}, got {cfg.path!r}")
    if cfg.frames < 1 or not cfg.fps > 0:
        raise UserError(f"--frames must be ≥ 1 and --fps > 0, got {cfg.frames} and {cfg.fps}")
    if cfg.export_format not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)}, got {cfg.export_format!r}")
    if cfg.medium_resolution < 2:
        raise UserError(f"--medium-resolution must be ≥ 2, got {cfg.medium_resolution}")


def run(cfg: RenderConfig) -> Path:
    from dataclasses import replace

    from .train.config import training_device
    from .train.runs import find_run, run_checkpoint

    _check(cfg)
    work = Path(cfg.work)
    run_dir = find_run(work, cfg.run_name)
    cfg = replace(cfg, run_name=run_dir.name)
    device = training_device(cfg.backend)
    inputs = {"checkpoint": run_checkpoint(run_dir), "sparse": work / "calibrate" / "sparse"}
    if inputs["checkpoint"] is None:
        raise UserError("the run has no checkpoint to render", run_dir)
    stage_dir = work / "render" / cfg.run_name

    def body(ctx: StageContext) -> None:
        _render_all(cfg, run_dir, device, ctx)

    return run_stage(stage_dir, "render", inputs, cfg, body, force=cfg.force)


def _render_all(cfg: RenderConfig, run_dir: Path, device: torch.device, ctx: StageContext) -> None:
    from .io import maps
    from .io.encoding import encode
    from .io.ply import encoded_colours, write_gaussian_ply
    from .train.config import sh_degree_at
    from .train.runs import load_run

    model, dataset, tcfg, step = load_run(run_dir, device, load_images=False)
    degree = sh_degree_at(step, tcfg.sh_degree_interval, tcfg.max_sh_degree)
    indices = dataset.split(cfg.split)
    views = [dataset.views[i] for i in indices]
    lo, hi = dataset.depth_range(indices)
    scale = depth_png_scale(hi)
    split_dir = ctx.staging / cfg.split
    render_s, clipped = 0.0, []
    with progress() as bar:
        task = bar.add_task(f"render {cfg.split}", total=len(views))
        for view in views:
            t0 = time.perf_counter()
            out = _render_view(model, view, degree, cfg.backend, device)
            render_s += time.perf_counter() - t0
            stem = Path(view.name).stem
            for kind in ("rgb", "clean", "medium"):  # in linear light: encoded as the photos were (SPEC §1a)
                maps.write_png(split_dir / kind / f"{stem}.png", encode(out[kind], dataset.encoding))
            maps.write_png(split_dir / "alpha" / f"{stem}.png", out["alpha"])
            for kind in ("depth", "transmission"):
                maps.write_npy(split_dir / kind / f"{stem}.npy", out[kind])
            clipped.append(maps.write_depth_png16(split_dir / "depth" / f"{stem}.png", out["depth"], scale)
                           ["clipped_fraction"])
            colour, _ = maps.colorize_depth(out["depth"], lo, hi)
            maps.write_png(split_dir / "depth_color" / f"{stem}.png", colour)
            bar.update(task, advance=1)
    fps = len(views) / render_s if render_s > 0 else None
    ctx.timings["render_views_s"] = round(render_s, 4)
    ctx.outputs.update({"split": cfg.split, "views": str(len(views))})
    ctx.extra.update({
        "run": cfg.run_name, "step": step, "sh_degree": degree, "device": device.type,
        "encoding": dataset.encoding,
        "render_fps": round(fps, 3) if fps else None,
        "size": [int(views[0].width), int(views[0].height)] if views else None,
        "depth": {"npy": "float32 z-depth in scene units, 0 where nothing is hit",
                  "png_scale": scale, "png": "uint16 = round(depth × png_scale), 0 where nothing is hit",
                  "png_clipped_fraction": max(clipped, default=0.0),
                  "color_range": [lo, hi], "colormap": "turbo, near = red, far = blue"},
    })

    if cfg.path != "none":
        frames, video_fps = _write_video(cfg, model, dataset, degree, device, ctx.staging / "video.mp4")
        ctx.outputs["video"] = "video.mp4"
        ctx.extra["video"] = {"path": cfg.path, "frames": frames, "fps": cfg.fps, "layout": "rgb | clean",
                              "render_fps": round(video_fps, 3) if video_fps else None}

    ply = model.to_ply()
    if ply is not None:  # a NeRF has none
        # for other viewers, which show SH colours as display values: encoded as the photos were
        write_gaussian_ply(ctx.staging / "point_cloud.ply", encoded_colours(ply, dataset.encoding))
        ctx.outputs["point_cloud"] = "point_cloud.ply"
        ctx.extra["gaussians"] = len(ply)
    grid = model.medium_grid(cfg.medium_resolution)
    if grid is not None:
        _write_npz(ctx.staging / "medium.npz", grid)
        ctx.outputs["medium"] = "medium.npz"
    if ply is not None:
        from .io.splat_viewers import write_cameras_json, write_clean_scene

        write_cameras_json(ctx.staging / "cameras.json", dataset.views)
        ctx.outputs["cameras"] = "cameras.json"
        if grid is not None:  # a medium: the Gaussians' colours are the clean scene's, the sky its background
            write_clean_scene(ctx.staging / "clean_scene.json", "point_cloud.ply",
                              encode(np.asarray(grid["background"], np.float64), dataset.encoding), degree,
                              dataset.views)
            ctx.outputs["clean_scene"] = "clean_scene.json"
    if cfg.export_format == "nerfstudio":
        points = None
        if ply is not None:
            # nerfstudio reads ply_file_path with open3d as points and colours (red green blue), which a
            # Gaussian PLY has not: the Gaussians' centres with their degree-0 colour go beside it.
            from .io.ply import sh_dc_to_rgb, write_point_ply

            write_point_ply(ctx.staging / "points3D.ply", ply.means,
                            encode(np.clip(sh_dc_to_rgb(ply.sh_dc), 0.0, 1.0), dataset.encoding))
            ctx.outputs["points3D"] = points = "points3D.ply"
        write_nerfstudio(ctx.staging / "transforms.json", Path(cfg.work), Path(cfg.work) / "render" / cfg.run_name,
                         dataset, points, "point_cloud.ply" if ply is not None else None)
        ctx.outputs["transforms"] = "transforms.json"
    rate = f"{fps:.1f} FPS" if fps else "no views"
    info(f"render: {len(views)} {cfg.split} views of {cfg.run_name} at {rate} (render only, "
         f"{views[0].width}×{views[0].height})" if views else f"render: no {cfg.split} views")
    if "video" in ctx.extra:
        info(f"render: video of {ctx.extra['video']['frames']} frames ({cfg.path}) at "
             f"{ctx.extra['video']['render_fps'] or 0:.1f} FPS")
    files = "".join(f", {ctx.outputs[key]}" for key in ("point_cloud", "cameras", "medium", "clean_scene", "transforms", "points3D", "video")
                    if key in ctx.outputs)
    info(f"render: images in {cfg.split}/{{rgb,clean,medium,depth,depth_color,transmission,alpha}}/{files} → "
         f"{Path(cfg.work) / 'render' / cfg.run_name}")


def _render_view(model, view, sh_degree: int, backend: str, device: torch.device) -> dict[str, np.ndarray]:
    """The components of one view as numpy arrays (the same function the viewer renders with)."""
    from .model.frames import render_frame
    from .scene.views import camera_from_view

    return render_frame(model, camera_from_view(view, device), sh_degree, backend)


def _write_video(cfg: RenderConfig, model, dataset, degree: int, device, path: Path) -> tuple[int, float | None]:
    from .io.encoding import to_uint8
    from .io.video import side_by_side, write_video
    from .scene.paths import interp_path, orbit_path

    keyframes = [dataset.views[i] for i in dataset.split("train")]
    make = orbit_path if cfg.path == "orbit" else interp_path
    path_views = make(keyframes, cfg.frames)
    clock = {"s": 0.0}

    def frames():
        with progress() as bar:
            task = bar.add_task(f"video ({cfg.path})", total=len(path_views))
            for view in path_views:
                t0 = time.perf_counter()
                out = _render_view(model, view, degree, cfg.backend, device)
                clock["s"] += time.perf_counter() - t0
                yield side_by_side(to_uint8(out["rgb"], dataset.encoding), to_uint8(out["clean"], dataset.encoding))
                bar.update(task, advance=1)

    count = write_video(path, frames(), cfg.fps)
    return count, (count / clock["s"] if clock["s"] > 0 else None)


def write_nerfstudio(path: Path, work: Path, stage_dir: Path, dataset, points_name: str | None,
                     gaussians_name: str | None) -> Path:
    """``transforms.json`` for the calibrated cameras at the size of their files (a run trained with
    --downscale still points at the full-size images), with the held-out views as nerfstudio's val/test;
    ``ply_file_path`` names the coloured points, ``gaussians_ply`` (our key) the Gaussian PLY."""
    import os

    from .common.atomic import write_json
    from .scene import colmap as colmap_io
    from .scene import pose_import

    images = pose_import.from_views(colmap_io.views(colmap_io.read_model(work / "calibrate" / "sparse")))
    paths = {i.name: Path(os.path.relpath(work / "calibrate" / "images" / i.name, stage_dir)).as_posix()
             for i in images}
    test = [dataset.views[k].name for k in dataset.split("test")]
    doc = pose_import.transforms_document(images, paths, ply_file_path=points_name, test_names=test)
    if gaussians_name is not None:
        doc["gaussians_ply"] = gaussians_name
    return write_json(path, doc)


def depth_png_scale(far: float) -> float:
    """1000 counts per scene unit (millimetres for a metric scene), divided by 10 until twice the far end of
    the depth range fits in 16 bits."""
    scale = 1000.0
    while scale > 1e-6 and 2 * far * scale > 65535:
        scale /= 10
    return scale


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    from .common.atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
