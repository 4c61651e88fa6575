"""Stage `calibrate`: camera poses from photos (pycolmap SfM) or from an existing COLMAP model.

Writes ``WORK/calibrate/``::

    images/        undistorted images (PINHOLE)        sparse/   the undistorted model (COLMAP bin)
    database.db    features and matches (SfM only)     report.json   registration statistics
    manifest.json  inputs, config, outputs, timings
"""

from __future__ import annotations

import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common import atomic
from .common.console import console, info, progress, warn
from .common.errors import UserError
from .common.stage import StageContext, run_stage
from .io.images import check_images, list_images
from .scene import colmap as colmap_io

MATCHERS = ("auto", "exhaustive", "sequential")
EXHAUSTIVE_LIMIT = 100  # auto: exhaustive matching up to this many images, sequential beyond


@dataclass
class CalibrateConfig:
    images: Path
    work: Path
    colmap: Path | None = None  # import this model instead of running SfM
    matcher: str = "auto"
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = True
    max_image_size: int = 1600
    mask: Path | None = None
    skip_bad: bool = False
    min_registered: float = 0.5
    seed: int = 0
    device: str = "auto"  # auto: pycolmap's CUDA SIFT/matching when pycolmap was built with CUDA
    force: bool = False
    num_threads: int = -1


def run(cfg: CalibrateConfig) -> Path:
    """Run (or skip) the stage; returns ``WORK/calibrate``."""
    _validate(cfg)
    names = list_images(cfg.images)
    stage_dir = Path(cfg.work) / "calibrate"
    inputs = {"images": cfg.images, "colmap": cfg.colmap, "mask": cfg.mask}

    def body(ctx: StageContext) -> None:
        good, bad = check_images(cfg.images, names, cfg.skip_bad)
        for name in bad:
            warn(f"{Path(cfg.images) / name}: unreadable image, skipped (--skip-bad)")
        if cfg.colmap is None and len(good) < 3:
            raise UserError(f"only {len(good)} readable image(s); calibration needs at least 3", cfg.images)
        if cfg.colmap is not None:
            report = _import_model(cfg, good, ctx)
        else:
            report = _run_sfm(cfg, good, ctx)
        report["skipped_unreadable"] = bad
        report["timings_s"] = dict(ctx.timings)
        atomic.write_json(ctx.staging / "report.json", report)
        ctx.outputs.update(
            {"images": "images", "sparse": "sparse", "report": "report.json"}
            | ({"database": "database.db"} if cfg.colmap is None else {})
        )
        ctx.extra["summary"] = {k: report[k] for k in ("registered", "total", "num_points3D")}
        print_report(report)

    out = run_stage(stage_dir, "calibrate", inputs, cfg, body, force=cfg.force)
    info(f"calibrate: outputs in {out} (images/, sparse/, report.json)")
    return out


def _validate(cfg: CalibrateConfig) -> None:
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise UserError(f"unknown device {cfg.device!r}; choose auto, cpu or cuda")
    if cfg.matcher not in MATCHERS:
        raise UserError(f"unknown matcher {cfg.matcher!r}; choose one of {', '.join(MATCHERS)}")
    if not 0.0 < cfg.min_registered <= 1.0:
        raise UserError(f"--min-registered must be in (0, 1], got {cfg.min_registered}")
    if cfg.mask is not None and not Path(cfg.mask).is_dir():
        raise UserError("mask folder not found", cfg.mask)
    if cfg.max_image_size is not None and cfg.max_image_size != -1 and cfg.max_image_size < 32:
        raise UserError(f"--max-image-size must be at least 32 (or -1 for full size), got {cfg.max_image_size}")
    import pycolmap

    try:
        pycolmap.CameraModelId.__members__[cfg.camera_model]
    except KeyError:
        known = ", ".join(pycolmap.CameraModelId.__members__)
        raise UserError(f"unknown camera model {cfg.camera_model!r}; COLMAP knows {known}") from None


# --------------------------------------------------------------------------------------------- SfM


def _run_sfm(cfg: CalibrateConfig, names: list[str], ctx: StageContext) -> dict:
    import pycolmap

    from .common.console import verbosity

    # glog's per-image chatter stays off the console unless -vv; our own errors say what failed.
    pycolmap.logging.minloglevel = 0 if verbosity() >= 2 else 3
    database = ctx.staging / "database.db"
    if cfg.device == "cuda" and not pycolmap.has_cuda:
        raise UserError("--device cuda: this pycolmap was built without CUDA (use --device auto or cpu)")
    use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and pycolmap.has_cuda)
    device = pycolmap.Device.cuda if use_cuda else pycolmap.Device.cpu

    with ctx.timed("extract"):
        _extract(cfg, names, database, device)
    matcher = cfg.matcher
    if matcher == "auto":
        matcher = "exhaustive" if len(names) <= EXHAUSTIVE_LIMIT else "sequential"
    with ctx.timed("match"):
        _match(cfg, database, len(names), matcher, device)

    sfm_dir = ctx.staging / ".sfm"
    sfm_dir.mkdir()
    with ctx.timed("map"):
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = cfg.seed
        options.mapper.random_seed = cfg.seed
        options.triangulation.random_seed = cfg.seed
        options.num_threads = cfg.num_threads
        options.ba_use_gpu = device == pycolmap.Device.cuda
        with console.status(f"incremental mapping of {len(names)} images"):
            models = _in_thread(
                lambda: pycolmap.incremental_mapping(database, cfg.images, sfm_dir, options=options)
            )
    if not models:
        raise UserError(
            f"structure from motion failed: no model could be built from {len(names)} images "
            "(too little overlap or texture?)",
            cfg.images,
        )
    rec = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    registered = rec.num_reg_images()
    fraction = registered / len(names)
    if fraction < cfg.min_registered:
        raise UserError(
            f"only {registered} of {len(names)} images registered ({fraction:.0%} < --min-registered "
            f"{cfg.min_registered:.0%})",
            cfg.images,
        )
    report = _statistics(rec, names)
    report["matcher"] = matcher
    report["num_models"] = len(models)

    with ctx.timed("undistort"):
        model_dir = sfm_dir / "largest"
        model_dir.mkdir()
        rec.write(str(model_dir))
        _undistort(model_dir, cfg.images, ctx.staging)
    shutil.rmtree(sfm_dir)
    report["normalization"] = _normalization(ctx.staging / "sparse")
    return report


def _extract(cfg: CalibrateConfig, names: list[str], database: Path, device) -> None:
    """SIFT on every image, in chunks so that the progress bar moves (one camera shared if asked)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.max_image_size
    extraction.num_threads = cfg.num_threads
    extraction.use_gpu = device == pycolmap.Device.cuda
    chunk = max(1, min(16, len(names) // 10))
    camera_id = -1
    with progress() as bar:
        task = bar.add_task("extract features", total=len(names))
        for start in range(0, len(names), chunk):
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = cfg.camera_model
            if cfg.mask is not None:
                reader.mask_path = str(cfg.mask)
            mode = pycolmap.CameraMode.PER_IMAGE
            if cfg.single_camera:
                mode = pycolmap.CameraMode.SINGLE
                reader.existing_camera_id = camera_id
            pycolmap.extract_features(
                database,
                cfg.images,
                image_names=names[start : start + chunk],
                camera_mode=mode,
                reader_options=reader,
                extraction_options=extraction,
                device=device,
            )
            if cfg.single_camera and camera_id == -1:
                with _open_db(database) as db:
                    camera_id = int(min(cam.camera_id for cam in db.read_all_cameras()))
            bar.update(task, completed=min(len(names), start + chunk))
    with _open_db(database) as db:
        n_images = db.num_images()
    if n_images != len(names):
        raise UserError(f"feature extraction read {n_images} of {len(names)} images", cfg.images)


def _match(cfg: CalibrateConfig, database: Path, n_images: int, matcher: str, device) -> None:
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.use_gpu = device == pycolmap.Device.cuda
    if matcher == "exhaustive":
        total = n_images * (n_images - 1) // 2
        call = lambda: pycolmap.match_exhaustive(database, matching_options=matching, device=device)  # noqa: E731
    else:
        pairing = pycolmap.SequentialPairingOptions()
        overlap = pairing.overlap
        total = sum(min(overlap, n_images - 1 - i) for i in range(n_images))
        call = lambda: pycolmap.match_sequential(  # noqa: E731
            database, matching_options=matching, pairing_options=pairing, device=device
        )
    with progress() as bar:
        task = bar.add_task(f"match ({matcher})", total=total)

        def poll() -> None:
            try:
                with _open_db(database) as db:
                    done = db.num_verified_image_pairs()
                bar.update(task, completed=min(done, total))
            except Exception:  # the writer holds the lock; try again next tick
                pass

        _in_thread(call, poll)
        bar.update(task, completed=total)


def _open_db(database: Path):
    """pycolmap's own Database (never Python's sqlite3: two SQLite copies in one process corrupt the file)."""
    import pycolmap

    return pycolmap.Database.open(str(database))


def _in_thread(call, poll=None, interval: float = 0.25):
    """Run a GIL-releasing pycolmap call in a worker thread; the main thread polls for progress."""
    result: dict = {}

    def target() -> None:
        try:
            result["value"] = call()
        except BaseException as exc:  # re-raised in the caller's thread
            result["error"] = exc

    worker = threading.Thread(target=target, daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(interval)
        if poll is not None:
            poll()
    if "error" in result:
        raise result["error"]
    return result.get("value")


# ------------------------------------------------------------------------------------------ import


def _import_model(cfg: CalibrateConfig, names: list[str], ctx: StageContext) -> dict:
    rec = colmap_io.read_model(cfg.colmap)
    available = set(names)
    registered = [im.name for im in rec.images.values() if colmap_io.is_registered(im)]
    missing = sorted(set(registered) - available)
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise UserError(f"model names {len(missing)} image(s) not in {cfg.images}: {shown}", cfg.colmap)
    report = _statistics(rec, names)
    report["source"] = str(Path(cfg.colmap).resolve())
    models = {cam.model_name for cam in rec.cameras.values()}
    with ctx.timed("undistort" if models - set(colmap_io.PINHOLE_MODELS) else "copy"):
        if models <= set(colmap_io.PINHOLE_MODELS):
            _copy_pinhole(rec, cfg.images, ctx.staging)
        else:
            _undistort(Path(cfg.colmap), cfg.images, ctx.staging)
    report["normalization"] = _normalization(ctx.staging / "sparse")
    return report


def _copy_pinhole(rec, image_dir: Path, staging: Path) -> None:
    """Already undistorted: copy the images and write the model as PINHOLE (SIMPLE_PINHOLE f → fx = fy = f)."""
    import pycolmap

    for cam in rec.cameras.values():
        if cam.model_name == "SIMPLE_PINHOLE":
            f, cx, cy = cam.params
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.params = [f, f, cx, cy]
    (staging / "images").mkdir()
    for image in rec.images.values():
        if colmap_io.is_registered(image):
            target = staging / "images" / image.name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(Path(image_dir) / image.name, target)
    (staging / "sparse").mkdir()
    rec.write_binary(str(staging / "sparse"))


def _undistort(model_dir: Path, image_dir: Path, staging: Path) -> None:
    import pycolmap

    out = staging / ".undistort"
    with console.status("undistorting images to PINHOLE"):
        _in_thread(lambda: pycolmap.undistort_images(out, model_dir, image_dir))
    shutil.move(str(out / "images"), staging / "images")
    shutil.move(str(out / "sparse"), staging / "sparse")
    shutil.rmtree(out)


# ------------------------------------------------------------------------------------------ report


def _statistics(rec, names: list[str]) -> dict:
    registered = sorted(im.name for im in rec.images.values() if colmap_io.is_registered(im))
    reg_set = set(registered)
    return {
        "registered": len(registered),
        "total": len(names),
        "unregistered": [n for n in names if n not in reg_set],
        "num_points3D": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0,
        "cameras": {int(cid): {"model": cam.model_name, "width": int(cam.width), "height": int(cam.height)}
                    for cid, cam in rec.cameras.items()},
    }


def _normalization(sparse_dir: Path) -> dict:
    rec = colmap_io.read_model(sparse_dir)
    centers = np.array(list(colmap_io.camera_centers(rec).values()))
    return colmap_io.scene_normalization(centers)


def print_report(report: dict) -> None:
    from rich.table import Table

    table = Table(title="calibration", show_header=False, title_justify="left")
    table.add_row("registered", f"{report['registered']} / {report['total']}")
    if report["unregistered"]:
        shown = ", ".join(report["unregistered"][:8]) + (" …" if len(report["unregistered"]) > 8 else "")
        table.add_row("not registered", shown)
    table.add_row("3-D points", str(report["num_points3D"]))
    table.add_row("mean track length", f"{report['mean_track_length']:.2f}")
    table.add_row("mean reprojection error", f"{report['mean_reprojection_error_px']:.3f} px")
    for step, seconds in report.get("timings_s", {}).items():
        table.add_row(f"time: {step}", f"{seconds:.2f} s")
    console.print(table)
