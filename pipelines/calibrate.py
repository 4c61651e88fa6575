"""Stage `calibrate`: camera poses from photos (pycolmap SfM), from an existing COLMAP model, or from an
LLFF / nerfstudio pose file (pipelines.scene.pose_import: the points triangulated with the poses fixed).

What it is given picks the reader: a folder of photos is read as it is; a video file, or a folder of
camera RAW files, is first made into one (pipelines.scene.captures: WORK/frames/, WORK/developed/).

Writes ``WORK/calibrate/``::

    images/        undistorted images (PINHOLE)        sparse/   the undistorted model (COLMAP bin)
    database.db    features and matches (SfM only)     report.json   registration statistics
    manifest.json  inputs, config, outputs, timings    overlay_mask.png  the SIFT mask, when one was found
    metadata.json  the photos' encoding (SPEC §1a), which every later stage reads

SfM (pycolmap, in-process): optional enhancement of the photos for feature extraction only
(pipelines.scene.enhance; the undistorted images are always the original pixels), a SIFT mask over
burnt-in overlays (pipelines.scene.overlay), one SIFT extraction (with settings for low contrast when the
photos are) whose strongest features the first pass matches, exhaustive or sequential matching
with loop closure by retrieval (pipelines.scene.sequence), incremental mapping (and the global mapper
where the incremental one splits the photos: pipelines.scene.mapper), a second pass with the rest of the
features for the images the largest model lacks (pipelines.scene.sfm), and undistortion of the largest
model. The same photos and seed give the same poses to the last bit on the CPU (see the note in
pipelines.scene.sfm); report.json records every choice.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common import atomic
from .common.console import console, info, progress, warn
from .common.errors import UserError
from .common.stage import StageContext, run_stage
from .io.images import check_images, list_images
from .scene import colmap as colmap_io
from .scene import captures, mapper, sfm
from .scene.dataset import SCENE_RECORD, choose_encoding

MATCHERS = ("auto", "exhaustive", "sequential")
OVERLAY_MODES = ("auto", "off")
# SIFT features per image (COLMAP's default is 8192). Matching is quadratic in it and bundle adjustment
# grows with it: on 41 synthetic 1280x720 frames (5.5 k descriptors a frame at 4096, the cap counting
# keypoints before their second orientations) 4096 took 130 s on 2 cores and 2048 took 71 s, with camera
# centres within 0.03 % of the scene radius of the truth either way. Photos with less texture (the beer
# frames, murky water) stay below the cap and are unaffected.
MAX_FEATURES = 2048


@dataclass
class CalibrateConfig:
    images: Path
    work: Path
    colmap: Path | None = None  # import this model instead of running SfM
    llff: Path | None = None  # import LLFF poses_bounds.npy (pipelines.scene.pose_import), points triangulated
    transforms: Path | None = None  # import a nerfstudio / instant-ngp transforms.json, points triangulated
    frames: int | None = None  # a video: about this many frames (pipelines.scene.video_frames)
    every: float | None = None  # a video: one frame per this many seconds instead
    matcher: str = "auto"  # auto: sequential on an ordered sequence, exhaustive otherwise
    mapper: str = "auto"  # auto: incremental, and the global mapper where the incremental one splits
    enhance: str = "auto"  # feature extraction only: auto | none | wb | clahe | dehaze
    max_features: int = MAX_FEATURES
    second_pass: bool = True  # retry the images that did not register with permissive settings
    fast: bool = False  # matching and the mapper on every core: faster, poses no longer bit-reproducible
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = True
    max_image_size: int = 1600
    mask: Path | None = None
    overlay: str = "auto"  # auto: find burnt-in overlays (timestamps, logos) and mask them for SIFT; off
    skip_bad: bool = False
    min_registered: float = 0.5
    seed: int = 0
    device: str = "auto"  # auto: pycolmap's CUDA SIFT/matching when pycolmap was built with CUDA
    force: bool = False
    num_threads: int = -1
    # how the photos' values relate to light (SPEC §1a): srgb | linear | auto (what a synth scene's
    # metadata.json beside the image folder says, else srgb: nearly every photo is sRGB-encoded)
    encoding: str = "auto"


def resolve_encoding(cfg: CalibrateConfig, kind: str = "folder") -> tuple[str, str]:
    """(encoding, why) for ``cfg.encoding`` (`dataset.choose_encoding`); with ``auto`` a video's frames and
    developed RAW photos are sRGB, as `captures` writes them."""
    if cfg.encoding == "auto" and kind in ("video", "raw"):
        return "srgb", f"{kind}: its frames are written sRGB-encoded"
    return choose_encoding(cfg.encoding, cfg.images)


def run(cfg: CalibrateConfig) -> Path:
    """Run (or skip) the stage; returns ``WORK/calibrate``."""
    _validate(cfg)
    given = cfg  # what the manifest records: the video or RAW folder itself
    # A video or a folder of RAW photos becomes a folder of photos first (pipelines.scene.captures).
    prepared = captures.prepare(cfg.images, cfg.work, target=cfg.frames, every_s=cfg.every, force=cfg.force)
    cfg = dataclasses.replace(cfg, images=prepared.images)
    names = list_images(cfg.images)
    stage_dir = Path(cfg.work) / "calibrate"
    inputs = {"images": given.images, "colmap": cfg.colmap, "mask": cfg.mask, "llff": cfg.llff,
              "transforms": cfg.transforms, "prepared": None if prepared.kind == "folder" else prepared.images}

    def body(ctx: StageContext) -> None:
        good, bad = check_images(cfg.images, names, cfg.skip_bad)
        for name in bad:
            warn(f"{Path(cfg.images) / name}: unreadable image, skipped (--skip-bad)")
        if cfg.colmap is None and len(good) < 3:
            raise UserError(f"only {len(good)} readable image(s); calibration needs at least 3", cfg.images)
        if cfg.colmap is not None:
            report = _import_model(cfg, good, ctx)
        elif cfg.llff is not None or cfg.transforms is not None:
            report = _import_poses(cfg, good, ctx)
        else:
            report = _run_sfm(cfg, good, ctx)
        report["skipped_unreadable"] = bad
        if prepared.record is not None:
            report[prepared.kind] = prepared.record  # "video": every kept frame and why; "raw": the decode
        report["timings_s"] = dict(ctx.timings)
        encoding, why = resolve_encoding(cfg, prepared.kind)
        report["encoding"] = {"encoding": encoding, "from": why}
        atomic.write_json(ctx.staging / "report.json", report)
        atomic.write_json(ctx.staging / SCENE_RECORD, {"encoding": encoding, "encoding_from": why})
        ctx.outputs.update(
            {"images": "images", "sparse": "sparse", "report": "report.json", "metadata": SCENE_RECORD}
            | ({"database": "database.db"} if cfg.colmap is None else {})
            | ({"overlay_mask": "overlay_mask.png"} if report.get("overlay", {}).get("masked") else {})
        )
        ctx.extra["summary"] = {k: report[k] for k in ("registered", "total", "num_points3D")}
        print_report(report)

    out = run_stage(stage_dir, "calibrate", inputs, given, body, force=cfg.force)
    info(f"calibrate: outputs in {out} (images/, sparse/, report.json)")
    return out


def _validate(cfg: CalibrateConfig) -> None:
    if cfg.encoding != "auto":
        choose_encoding(cfg.encoding, cfg.images)  # an unknown one is refused before any work
    given = [flag for flag, value in (("--colmap", cfg.colmap), ("--llff", cfg.llff),
                                      ("--transforms", cfg.transforms)) if value is not None]
    if len(given) > 1:
        raise UserError(f"{' and '.join(given)} both give poses; choose one")
    captures.check_options(cfg.images, cfg.frames, cfg.every)
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise UserError(f"unknown device {cfg.device!r}; choose auto, cpu or cuda")
    if cfg.mapper not in mapper.MAPPERS:
        raise UserError(f"unknown mapper {cfg.mapper!r}; choose one of {', '.join(mapper.MAPPERS)}")
    if cfg.matcher not in MATCHERS:
        raise UserError(f"unknown matcher {cfg.matcher!r}; choose one of {', '.join(MATCHERS)}")
    from .scene.enhance import METHODS

    if cfg.enhance not in METHODS:
        raise UserError(f"unknown enhancement {cfg.enhance!r}; choose one of {', '.join(METHODS)}")
    if cfg.overlay not in OVERLAY_MODES:
        raise UserError(f"unknown overlay mode {cfg.overlay!r}; choose auto or off")
    if cfg.max_features < 64:
        raise UserError(f"--max-features must be at least 64, got {cfg.max_features}")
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


def _run_sfm(cfg: CalibrateConfig, names: list[str], ctx: StageContext) -> dict:
    import pycolmap

    from .common.console import verbosity

    # glog's per-image chatter stays off the console unless -vv; our own errors say what failed.
    pycolmap.logging.minloglevel = 0 if verbosity() >= 2 else 3
    if cfg.device == "cuda" and not pycolmap.has_cuda:
        raise UserError("--device cuda: this pycolmap was built without CUDA (use --device auto or cpu)")
    use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and pycolmap.has_cuda)
    device = pycolmap.Device.cuda if use_cuda else pycolmap.Device.cpu
    pycolmap.set_random_seed(cfg.seed)
    opts = sfm_options(cfg)

    with ctx.timed("enhance"):
        plan_enhance, feature_dir = _enhance(cfg, names, ctx.staging)
    profile = "low-contrast" if plan_enhance.low_contrast and cfg.enhance != "none" else "default"
    with ctx.timed("overlay"):
        overlay_record, overlay_masks = _overlay_masks(cfg, names, ctx.staging)
    if overlay_masks is not None:
        opts = dataclasses.replace(opts, mask=overlay_masks)
    database = ctx.staging / "database.db"
    sfm_dir = ctx.staging / ".sfm"
    sfm_dir.mkdir()
    # Features decided once (pipelines.scene.sfm): SIFT at the second pass's cap into a store, the first
    # pass's subset into the database.
    store = sfm_dir / "features.db"
    stored = dataclasses.replace(opts, max_features=max(opts.max_features, sfm.SECOND_PASS_FEATURES))
    extraction = sfm.sift_options(stored, profile, device)
    with ctx.timed("extract"):
        sfm.insert_in_order(opts, names, feature_dir, store)
        shutil.copy(store, database)  # the same image and camera rows (ids), no features yet
        sfm.extract(stored, names, feature_dir, store, extraction, device, "extract features")
        left_out = sfm.write_first_pass(store, database, names, opts.max_features, sfm.covariant(extraction))
    with ctx.timed("match"):
        matching = sfm.match_options(opts, device, guided=profile != "default")
        # The bag-of-words similarity serves both the auto choice and the loop closures: computed once, if at all.
        similarity = functools.cache(lambda: sfm.bag_of_words_similarity(names, database, cfg.seed))
        choice = sfm.choose_matcher(opts, names, similarity)
        pairs = sfm.image_pairs(choice, names, similarity)
        sfm.match(database, names, pairs, matching, device, ctx.staging, f"match ({choice['used']})",
               sfm.verification_options(opts), cfg.seed)
        choice["pairs"] = len(pairs)

    with ctx.timed("map"):
        models, rec, mapper_record = mapper.choose_model(opts, cfg.mapper, database, sfm_dir, len(names), device)
    model_dir = sfm_dir / "largest"
    model_dir.mkdir()
    if rec is not None:
        rec.write(str(model_dir))
    passes = {name: 1 for name in sfm.registered_names(rec)} if rec is not None else {}
    missing_first = [n for n in names if n not in passes]
    second_plan = None
    # The second pass maps incrementally; a global model is not handed to it.
    if missing_first and cfg.second_pass and mapper_record["used"] == "incremental":
        first_pass_s = sum(ctx.timings.get(k, 0.0) for k in ("extract", "match", "map"))
        with ctx.timed("second_pass"):
            second, second_plan = sfm.second_pass(opts, names, missing_first, feature_dir, database, store,
                                                  left_out, model_dir if rec is not None else None, sfm_dir,
                                                  device, pairs, profile, first_pass_s)
        if second is not None:
            rec = second
            rec.write(str(model_dir))
            passes = {name: passes.get(name, 2) for name in sfm.registered_names(rec)}
    if rec is None:
        raise UserError(
            f"structure from motion failed: no model could be built from {len(names)} images "
            "(too little overlap or texture?)",
            cfg.images,
        )
    registered = rec.num_reg_images()
    fraction = registered / len(names)
    if fraction < cfg.min_registered:
        raise UserError(
            f"only {registered} of {len(names)} images registered ({fraction:.0%} < --min-registered "
            f"{cfg.min_registered:.0%})",
            cfg.images,
        )
    report = colmap_io.model_statistics(rec, names)
    report["matcher"] = choice
    report["mapper"] = mapper_record
    report["num_models"] = len(models) or len(mapper_record.get("models", []))
    report["models"] = {"first_pass": sfm.model_sizes(models) if models else mapper_record.get("models", [])}
    report["enhance"] = plan_enhance.record()
    report["overlay"] = overlay_record
    report["sift"] = sfm.sift_record(extraction, profile) | {
        "extracted_max_num_features": int(extraction.sift.max_num_features),
        "max_num_features": opts.max_features,
        "first_pass_subset": ("coarsest features first" if sfm.covariant(extraction)
                              else "as SIFT caps: whole scale levels, coarsest first"),
        "features_left_for_second_pass": int(sum(left_out.values()))}
    report["guided_matching"] = bool(matching.guided_matching)
    report["registered_in_pass"] = {name: passes[name] for name in names if name in passes}
    if not cfg.second_pass:
        report["second_pass"] = "off (--no-second-pass)"
    elif mapper_record["used"] != "incremental" and missing_first:
        report["second_pass"] = "not run: the second pass maps incrementally, and the global mapper's model was kept"
    elif len(missing_first) == 0:
        report["second_pass"] = "not needed: every image registered in the first pass"
    elif second_plan.skipped:
        report["second_pass"] = second_plan.skipped
    else:
        added = sum(v == 2 for v in passes.values())
        stopped = ", stopped at its time budget" if second_plan.budget_hit else ""
        report["second_pass"] = (f"tried {len(second_plan.tried)} image(s) with {len(second_plan.neighbours)} "
                                 f"registered neighbours, registered {added}{stopped}")
    if second_plan is not None:
        report["second_pass_detail"] = second_plan.record()
        report["models"]["second_pass"] = second_plan.models
        report["models"]["joined"] = second_plan.joined
    budget_hit = second_plan is not None and second_plan.budget_hit
    report["determinism"] = {
        "seed": cfg.seed, "image_ids": "name order",
        "mapper_threads": "all (--fast)" if cfg.fast else 1,
        "matcher_threads": "all (--fast)" if cfg.fast else 1,
        "reproducible": not cfg.fast and not use_cuda and not budget_hit,
    }

    with ctx.timed("undistort"):
        # Undistort from the original photos: the enhanced copies were for feature extraction only.
        colmap_io.undistort(model_dir, cfg.images, ctx.staging)
    shutil.rmtree(sfm_dir)
    if overlay_masks is not None:
        shutil.rmtree(overlay_masks)
    if feature_dir != Path(cfg.images):
        shutil.rmtree(feature_dir)
    report["normalization"] = colmap_io.normalization(ctx.staging / "sparse")
    return report


def sfm_options(cfg: CalibrateConfig):
    """The SfM calls' view of the config."""
    from dataclasses import fields

    return sfm.SfmOptions(**{f.name: getattr(cfg, f.name) for f in fields(sfm.SfmOptions)})


def _enhance(cfg: CalibrateConfig, names: list[str], staging: Path):
    """The enhancement plan, and the folder feature extraction reads (the photos themselves when unchanged)."""
    from .io.images import read_image
    from .scene import enhance

    def glance(name: str) -> np.ndarray:  # a quarter-size decode: the statistics are percentiles
        import cv2

        data = np.fromfile(str(Path(cfg.images) / name), dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_REDUCED_COLOR_4 | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            return read_image(Path(cfg.images) / name)  # raises the usual one-line error
        return np.ascontiguousarray(image[:, :, ::-1])

    def read(name: str) -> np.ndarray:
        return read_image(Path(cfg.images) / name)

    with console.status("measuring colour cast and contrast"):
        plan = enhance.plan(cfg.enhance, names, glance)
    if not plan.changes_pixels:
        return plan, Path(cfg.images)
    out = staging / ".enhanced"
    with progress() as bar:
        task = bar.add_task(f"enhance for features ({', '.join(plan.record()['applied'])})", total=len(names))
        enhance.write_enhanced(plan, cfg.images, names, out, read, lambda: bar.advance(task))
    return plan, out


def _overlay_masks(cfg: CalibrateConfig, names: list[str], staging: Path) -> tuple[dict, Path | None]:
    """Find burnt-in overlays and write COLMAP masks for them: (the report's record, the mask folder or None).

    ``--mask`` wins: the user's masks are used as they are and nothing is looked for. The mask found is
    also kept as ``overlay_mask.png`` in the stage folder, to look at.
    """
    import cv2

    from .scene import overlay

    if cfg.mask is not None:
        return {"masked": False, "reason": "not checked: --mask given"}, None
    if cfg.overlay == "off":
        return {"masked": False, "reason": "not checked: --no-overlay-mask"}, None

    def grey(name: str) -> np.ndarray:  # half size: text strokes a few pixels wide survive it
        data = np.fromfile(str(Path(cfg.images) / name), dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_2 | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            raise UserError("cannot be read as an image", Path(cfg.images) / name)
        return image

    from .io.images import read_image

    first = read_image(Path(cfg.images) / names[0])
    with console.status("looking for burnt-in overlays"):
        found = overlay.detect(names, grey, (first.shape[1], first.shape[0]))
    record = found.record()
    if found.mask is None:
        return record, None
    info(f"calibrate: overlay: {found.reason}")
    _, png = cv2.imencode(".png", found.mask)
    atomic.write_bytes(staging / "overlay_mask.png", png.tobytes())
    folder = staging / ".overlay_masks"
    folder.mkdir()
    for name in names:  # COLMAP reads <mask_path>/<image name>.png
        target = folder / f"{name}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(png.tobytes())
    record["mask_file"] = "overlay_mask.png"
    return record, folder


# ------------------------------------------------------------------------------------------ import


def _import_model(cfg: CalibrateConfig, names: list[str], ctx: StageContext) -> dict:
    rec = colmap_io.read_model(cfg.colmap)
    colmap_io.check_model_images(rec, names, cfg.images, cfg.colmap)
    report = colmap_io.model_statistics(rec, names)
    report["source"] = str(Path(cfg.colmap).resolve())
    pinhole = colmap_io.is_pinhole(rec)
    with ctx.timed("copy" if pinhole else "undistort"):
        if pinhole:
            colmap_io.copy_pinhole(rec, cfg.images, ctx.staging)
        else:
            colmap_io.undistort(Path(cfg.colmap), cfg.images, ctx.staging)
    report["normalization"] = colmap_io.normalization(ctx.staging / "sparse")
    return report


def _import_poses(cfg: CalibrateConfig, names: list[str], ctx: StageContext) -> dict:
    """Poses from --llff or --transforms, points triangulated with them fixed, then as --colmap."""
    import pycolmap

    from .common.console import verbosity
    from .scene import pose_import

    with ctx.timed("read_poses"):
        if cfg.llff is not None:
            posed, record = pose_import.read_llff(cfg.llff, cfg.images, names)
        else:
            posed, record = pose_import.read_transforms(cfg.transforms, cfg.images, names)
    device = pycolmap.Device.cuda if cfg.device == "cuda" or (cfg.device == "auto" and pycolmap.has_cuda) \
        else pycolmap.Device.cpu
    pycolmap.logging.minloglevel = 0 if verbosity() >= 2 else 3
    with ctx.timed("triangulate"):
        rec, choice = pose_import.triangulate(posed, cfg.images, ctx.staging, sfm_options(cfg), device, cfg.seed)
    if rec.num_points3D() == 0:
        raise UserError("no 3-D points could be triangulated with the imported poses (do they belong to "
                        "these images?)", cfg.llff or cfg.transforms)
    model_dir = ctx.staging / ".imported"
    model_dir.mkdir()
    rec.write(str(model_dir))
    report = colmap_io.model_statistics(rec, names)
    report["poses"] = record
    report["matcher"] = choice
    with ctx.timed("copy" if colmap_io.is_pinhole(rec) else "undistort"):
        if colmap_io.is_pinhole(rec):
            colmap_io.copy_pinhole(rec, cfg.images, ctx.staging)
        else:
            colmap_io.undistort(model_dir, cfg.images, ctx.staging)
    shutil.rmtree(model_dir)
    report["normalization"] = colmap_io.normalization(ctx.staging / "sparse")
    return report


# ------------------------------------------------------------------------------------------ report


def print_report(report: dict) -> None:
    from rich.table import Table

    table = Table(title="calibration", show_header=False, title_justify="left")
    table.add_row("registered", f"{report['registered']} / {report['total']}")
    if report["unregistered"]:
        shown = ", ".join(report["unregistered"][:8]) + (" …" if len(report["unregistered"]) > 8 else "")
        table.add_row("not registered", shown)
    table.add_row("3-D points", str(report["num_points3D"]))
    if "overlay" in report:
        table.add_row("overlay", report["overlay"]["reason"])
    table.add_row("mean track length", f"{report['mean_track_length']:.2f}")
    table.add_row("mean reprojection error", f"{report['mean_reprojection_error_px']:.3f} px")
    if "encoding" in report:
        table.add_row("encoding", f"{report['encoding']['encoding']} ({report['encoding']['from']})")
    for step, seconds in report.get("timings_s", {}).items():
        table.add_row(f"time: {step}", f"{seconds:.2f} s")
    console.print(table)
