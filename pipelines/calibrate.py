"""Stage `calibrate`: camera poses from photos (pycolmap SfM) or from an existing COLMAP model.

Writes ``WORK/calibrate/``::

    images/        undistorted images (PINHOLE)        sparse/   the undistorted model (COLMAP bin)
    database.db    features and matches (SfM only)     report.json   registration statistics
    manifest.json  inputs, config, outputs, timings

SfM (pycolmap, in-process): optional enhancement of the photos for feature extraction only
(pipelines.scene.enhance; the undistorted images are always the original pixels), SIFT with settings for
low contrast when the photos are, exhaustive or sequential matching with loop closure by retrieval
(pipelines.scene.sequence), incremental mapping, a second pass with permissive settings for the images
that did not register, and undistortion of the largest model. The same photos and seed give the same
poses to the last bit on the CPU (see the note under "SfM" below); report.json records every choice.
"""

from __future__ import annotations

import functools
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
    matcher: str = "auto"  # auto: sequential on an ordered sequence, exhaustive otherwise
    enhance: str = "auto"  # feature extraction only: auto | none | wb | clahe | dehaze
    max_features: int = MAX_FEATURES
    second_pass: bool = True  # retry the images that did not register with permissive settings
    fast: bool = False  # the mapper on every core: faster, poses no longer bit-reproducible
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
    from .scene.enhance import METHODS

    if cfg.enhance not in METHODS:
        raise UserError(f"unknown enhancement {cfg.enhance!r}; choose one of {', '.join(METHODS)}")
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


# --------------------------------------------------------------------------------------------- SfM
#
# Determinism: COLMAP numbers images in the order its extraction threads finish, so two runs gave
# different image ids, hence different pair order, initial pair and poses. An ordering pass inserts every
# image first, single-threaded in name order, at a 32-pixel size with one feature (a fraction of a
# second), and clears those features; the real extraction then fills the existing rows with whatever
# thread count. Every RANSAC and mapper seed is set from --seed, as is each worker thread's generator,
# and the mapper, bundle adjustment included, runs on one thread unless --fast.

SEQUENCE_WINDOW = 10      # sequential matching: each frame with the next 10 (COLMAP's default overlap)
LOOP_PAIRS_PER_IMAGE = 5  # loop closure: each frame with its 5 most similar frames beyond the window
LOW_CONTRAST_PEAK = 0.002  # SIFT peak threshold for low-contrast photos (COLMAP's default is 0.02 / 3)
SECOND_PASS_PEAK = 0.001


def _sift_options(cfg: CalibrateConfig, profile: str, device):
    """pycolmap extraction options for a profile: default, low-contrast or permissive (second pass)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.max_image_size
    extraction.num_threads = cfg.num_threads
    extraction.use_gpu = device == pycolmap.Device.cuda
    extraction.sift.max_num_features = cfg.max_features
    if profile in ("low-contrast", "permissive"):
        extraction.sift.peak_threshold = LOW_CONTRAST_PEAK if profile == "low-contrast" else SECOND_PASS_PEAK
        extraction.sift.estimate_affine_shape = True
    if profile == "permissive":
        extraction.sift.domain_size_pooling = True
    return extraction


def _sift_record(extraction, profile: str) -> dict:
    sift = extraction.sift
    return {"profile": profile, "max_num_features": int(sift.max_num_features),
            "peak_threshold": round(float(sift.peak_threshold), 6),
            "estimate_affine_shape": bool(sift.estimate_affine_shape),
            "domain_size_pooling": bool(sift.domain_size_pooling), "max_image_size": int(extraction.max_image_size)}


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

    with ctx.timed("enhance"):
        plan, feature_dir = _enhance(cfg, names, ctx.staging)
    profile = "low-contrast" if plan.low_contrast and cfg.enhance != "none" else "default"
    database = ctx.staging / "database.db"
    extraction = _sift_options(cfg, profile, device)
    with ctx.timed("extract"):
        _insert_in_order(cfg, names, feature_dir, database)
        _extract(cfg, names, feature_dir, database, extraction, device, "extract features")
    with ctx.timed("match"):
        matching = _match_options(cfg, device, guided=profile != "default")
        # The bag-of-words similarity serves both the auto choice and the loop closures: computed once, if at all.
        similarity = functools.cache(lambda: _similarity(names, database, cfg.seed))
        choice = _choose_matcher(cfg, names, similarity)
        pairs = _pairs(choice, names, similarity)
        _match(database, names, pairs, matching, device, ctx.staging, f"match ({choice['used']})",
               _verification_options(cfg), cfg.seed)
        choice["pairs"] = len(pairs)

    sfm_dir = ctx.staging / ".sfm"
    sfm_dir.mkdir()
    with ctx.timed("map"):
        models = _map(cfg, database, sfm_dir / "pass1", len(names), device)
    model_dir = sfm_dir / "largest"
    model_dir.mkdir()
    rec = _largest(models) if models else None
    if rec is not None:
        rec.write(str(model_dir))
    passes = {name: 1 for name in _registered_names(rec)} if rec is not None else {}
    missing_first = [n for n in names if n not in passes]
    if missing_first and cfg.second_pass:
        with ctx.timed("second_pass"):
            second = _second_pass(cfg, names, missing_first, feature_dir, database,
                                  model_dir if rec is not None else None, sfm_dir, device, pairs)
        if second is not None:
            rec = second
            rec.write(str(model_dir))
            passes.update({name: 2 for name in _registered_names(rec) if name not in passes})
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
    report = _statistics(rec, names)
    report["matcher"] = choice
    report["num_models"] = len(models)
    report["enhance"] = plan.record()
    report["sift"] = _sift_record(extraction, profile)
    report["guided_matching"] = bool(matching.guided_matching)
    report["registered_in_pass"] = {name: passes[name] for name in names if name in passes}
    if not cfg.second_pass:
        report["second_pass"] = "off (--no-second-pass)"
    elif len(missing_first) == 0:
        report["second_pass"] = "not needed: every image registered in the first pass"
    else:
        added = sum(v == 2 for v in passes.values())
        report["second_pass"] = f"tried {len(missing_first)} image(s), registered {added}"
    report["determinism"] = {
        "seed": cfg.seed, "image_ids": "name order",
        "mapper_threads": "all (--fast)" if cfg.fast else 1,
        "reproducible": not cfg.fast and not use_cuda,
    }

    with ctx.timed("undistort"):
        # Undistort from the original photos: the enhanced copies were for feature extraction only.
        _undistort(model_dir, cfg.images, ctx.staging)
    shutil.rmtree(sfm_dir)
    if feature_dir != Path(cfg.images):
        shutil.rmtree(feature_dir)
    report["normalization"] = _normalization(ctx.staging / "sparse")
    return report


def _registered_names(rec) -> list[str]:
    return sorted(im.name for im in rec.images.values() if colmap_io.is_registered(im))


def _largest(models: dict):
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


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


def _reader_options(cfg: CalibrateConfig):
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    if cfg.mask is not None:
        reader.mask_path = str(cfg.mask)
    return reader


def _camera_mode(cfg: CalibrateConfig):
    import pycolmap

    return pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.PER_IMAGE


def _insert_in_order(cfg: CalibrateConfig, names: list[str], image_dir: Path, database: Path) -> None:
    """Create every image row (and its camera) in name order, without features (see the note above)."""
    import pycolmap

    ordering = pycolmap.FeatureExtractionOptions()
    ordering.max_image_size = 32
    ordering.num_threads = 1
    ordering.sift.max_num_features = 1
    _in_thread(lambda token: pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=_camera_mode(cfg), reader_options=_reader_options(cfg),
        extraction_options=ordering, device=pycolmap.Device.cpu, cancellation_token=token))
    with _open_db(database) as db:
        db.clear_keypoints()
        db.clear_descriptors()
        ids = {im.name: im.image_id for im in db.read_all_images()}
    if [ids.get(n) for n in names] != sorted(ids.values()) or len(ids) != len(names):
        raise UserError(f"feature extraction read {len(ids)} of {len(names)} images", cfg.images)


def _chunks(items: list, parts: int, minimum: int) -> list[list]:
    size = max(minimum, -(-len(items) // parts))
    return [items[i : i + size] for i in range(0, len(items), size)]


# Progress comes from calling pycolmap on chunks, never from reading the database while it writes:
# COLMAP aborts the process ("SQLite error: database is locked") when a reader holds the file as it
# commits. Six to twelve calls cost about 1 s over one (71 beer frames: 15.9 s against 14.9-15.7 s).


def _extract(cfg: CalibrateConfig, names: list[str], image_dir: Path, database: Path, extraction, device,
             label: str) -> None:
    """SIFT into the existing image rows, a few chunks of images per call so that the bar moves."""
    import pycolmap

    with progress() as bar:
        task = bar.add_task(label, total=len(names))
        for part in _chunks(names, 6, 8):
            _in_thread(lambda token, part=part: pycolmap.extract_features(
                database, image_dir, image_names=part, camera_mode=_camera_mode(cfg),
                reader_options=_reader_options(cfg), extraction_options=extraction, device=device,
                cancellation_token=token))
            bar.advance(task, len(part))
    with _open_db(database) as db:
        wanted = set(names)
        missing = sum(1 for im in db.read_all_images() if im.name in wanted and not db.exists_keypoints(im.image_id))
    if missing:
        raise UserError(f"feature extraction failed on {missing} of {len(names)} image(s)", cfg.images)


def _match_options(cfg: CalibrateConfig, device, guided: bool):
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.use_gpu = device == pycolmap.Device.cuda
    matching.guided_matching = guided
    return matching


def _verification_options(cfg: CalibrateConfig, permissive: bool = False):
    import pycolmap

    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = cfg.seed
    if permissive:
        verification.min_num_inliers = 10
    return verification


def _choose_matcher(cfg: CalibrateConfig, names: list[str], similarity) -> dict:
    """exhaustive or sequential, and why (auto: a numeric run of names or neighbours far more alike)."""
    from .scene import sequence

    if cfg.matcher != "auto":
        return {"requested": cfg.matcher, "used": cfg.matcher, "reason": "asked for"}
    if len(names) <= 2 * SEQUENCE_WINDOW + 1:
        return {"requested": "auto", "used": "exhaustive",
                "reason": f"{len(names)} images: a sequence window of {SEQUENCE_WINDOW} matches nearly every pair"}
    if sequence.numeric_run(names):
        return {"requested": "auto", "used": "sequential",
                "reason": f"names form a numeric run ({sequence.describe_names(names)})"}
    ordered, ratio = sequence.looks_sequential(similarity(), SEQUENCE_WINDOW)
    if ordered:
        return {"requested": "auto", "used": "sequential", "neighbour_ratio": round(ratio, 3),
                "reason": f"consecutive images are {ratio:.1f}x more alike than distant ones "
                          f"(> {sequence.SEQUENCE_RATIO:g})"}
    return {"requested": "auto", "used": "exhaustive", "neighbour_ratio": round(ratio, 3),
            "reason": f"no order in names or content (neighbour similarity ratio {ratio:.1f} "
                      f"<= {sequence.SEQUENCE_RATIO:g})"}


def _similarity(names: list[str], database: Path, seed: int) -> np.ndarray:
    from .scene import sequence

    with _open_db(database) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        descriptors = [np.asarray(db.read_descriptors(ids[n]).data) for n in names]
    return sequence.similarity_matrix(descriptors, seed=seed)


def _pairs(choice: dict, names: list[str], similarity) -> list[tuple[str, str]]:
    """The image pairs to match: all of them, or the sequence window plus retrieved loop closures."""
    from .scene import sequence

    n = len(names)
    if choice["used"] == "exhaustive":
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    window = sequence.sequential_pairs(n, SEQUENCE_WINDOW)
    loops = sequence.loop_pairs(similarity(), LOOP_PAIRS_PER_IMAGE, SEQUENCE_WINDOW + 1)
    choice.update(window=SEQUENCE_WINDOW, loop_closure_pairs=len(loops - window))
    return [(names[i], names[j]) for i, j in sorted(window | loops)]


def _match(database: Path, names: list[str], pairs: list[tuple[str, str]], matching, device, staging: Path,
           label: str, verification, seed: int) -> None:
    """Match and verify the given pairs (pairs already in the database are skipped by COLMAP)."""
    import pycolmap

    pairs_file = staging / ".pairs.txt"
    with progress() as bar:
        task = bar.add_task(label, total=len(pairs))
        for part in _chunks(pairs, 12, 64):
            pairs_file.write_text("".join(f"{a} {b}\n" for a, b in part))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = pairs_file
            _in_thread(lambda token, pairing=pairing: pycolmap.match_image_pairs(
                database, matching_options=matching, pairing_options=pairing, verification_options=verification,
                device=device, cancellation_token=token), seed=seed)
            bar.advance(task, len(part))
    pairs_file.unlink()


def _mapping_options(cfg: CalibrateConfig, device, permissive: bool = False):
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = cfg.seed
    options.mapper.random_seed = cfg.seed
    options.triangulation.random_seed = cfg.seed
    options.num_threads = cfg.num_threads
    options.ba_use_gpu = device == pycolmap.Device.cuda
    if not cfg.fast:
        # One thread for the whole mapper: with more, about one run in six of the same database ended in
        # another model (a murky 20-view scene, six runs), and Ceres' threaded reductions are not bit-exact.
        options.num_threads = 1
        options.mapper.num_threads = 1
        options.ba_min_num_residuals_for_cpu_multi_threading = 2**31 - 1
    if permissive:
        options.min_num_matches = 10
        options.mapper.abs_pose_min_num_inliers = 15
        options.mapper.abs_pose_min_inlier_ratio = 0.15
    return options


def _map(cfg: CalibrateConfig, database: Path, out: Path, n_images: int, device, input_path: Path | None = None,
         permissive: bool = False, label: str = "incremental mapping") -> dict:
    import pycolmap

    out.mkdir(parents=True)
    options = _mapping_options(cfg, device, permissive)
    registered = {"n": 0}

    def next_image() -> None:  # called by the mapper (its thread) before each new image is registered
        registered["n"] += 1

    with progress() as bar:
        task = bar.add_task(f"{label} (images tried)", total=n_images)
        models = _in_thread(
            lambda token: pycolmap.incremental_mapping(
                database, cfg.images, out, options=options, input_path=str(input_path or ""),
                next_image_callback=next_image, cancellation_token=token),
            lambda: bar.update(task, completed=min(registered["n"], n_images)), seed=cfg.seed, cancellable=True)
        bar.update(task, completed=n_images)
    return models or {}


def _second_pass(cfg: CalibrateConfig, names: list[str], missing: list[str], feature_dir: Path, database: Path,
                 model_dir: Path | None, sfm_dir: Path, device, first_pairs: list[tuple[str, str]]):
    """Permissive SIFT and matching for the images that did not register, then mapping continues.

    A fresh database keeps the registered images' features and matches (same ids, by the ordering
    pass); the missing images get new features (lower peak threshold, domain-size pooling, affine
    shape) and are matched against every image with guided matching (when no model was built at all,
    the first pass's pairs are matched again); the mapper resumes from the first model, if any, with
    looser registration thresholds. Returns the new model, or None if it is no better.
    """
    import pycolmap

    info(f"calibrate: {len(missing)} image(s) did not register; second pass with permissive settings")
    second_db = sfm_dir / "database2.db"
    _insert_in_order(cfg, names, feature_dir, second_db)
    keep = set(names) - set(missing)
    with _open_db(database) as old, _open_db(second_db) as new:
        ids = {im.name: im.image_id for im in old.read_all_images()}
        new_ids = {im.name: im.image_id for im in new.read_all_images()}
        if ids != new_ids:
            return None
        kept_ids = {ids[n] for n in keep}
        for name in sorted(keep):
            new.write_keypoints(ids[name], old.read_keypoints(ids[name]))
            new.write_descriptors(ids[name], old.read_descriptors(ids[name]))
        pair_ids, matches = old.read_all_matches()
        for pair_id, m in zip(pair_ids, matches):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if a in kept_ids and b in kept_ids:
                new.write_matches(a, b, m)
        pair_ids, geometries = old.read_two_view_geometries()
        for pair_id, g in zip(pair_ids, geometries):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if a in kept_ids and b in kept_ids:
                new.write_two_view_geometry(a, b, g)
    extraction = _sift_options(cfg, "permissive", device)
    _extract(cfg, missing, feature_dir, second_db, extraction, device, "extract features (second pass)")
    if len(missing) == len(names):
        pairs = first_pairs
    else:
        pairs = sorted({tuple(sorted((m, other))) for m in missing for other in names if other != m})
    _match(second_db, names, pairs, _match_options(cfg, device, guided=True), device, sfm_dir,
           "match (second pass)", _verification_options(cfg, permissive=True), cfg.seed)
    models = _map(cfg, second_db, sfm_dir / "pass2", len(names), device, input_path=model_dir, permissive=True,
                  label="mapping (second pass)")
    if not models:
        return None
    best = _largest(models)
    before = pycolmap.Reconstruction(str(model_dir)).num_reg_images() if model_dir is not None else 0
    if best.num_reg_images() <= before:
        return None
    shutil.move(str(second_db), database)
    return best


def _open_db(database: Path):
    """pycolmap's own Database (never Python's sqlite3: two SQLite copies in one process corrupt the file)."""
    import pycolmap

    return pycolmap.Database.open(str(database))


def _in_thread(call, poll=None, interval: float = 0.25, seed: int = 0, cancellable: bool = False):
    """Run a GIL-releasing pycolmap call in a worker thread; the main thread polls for progress.

    ``call(token)`` gets a pycolmap CancellationToken: on Ctrl-C the token is cancelled (``cancellable``
    calls only), the worker is waited for, and KeyboardInterrupt propagates (the stage's staging folder
    is discarded).
    COLMAP's random generator is per thread, so the worker seeds its own with ``seed``.
    """
    import pycolmap

    token = pycolmap.CancellationToken()
    result: dict = {}
    began = threading.Event()

    def target() -> None:
        began.set()
        try:
            pycolmap.set_random_seed(seed)
            result["value"] = call(token)
        except BaseException as exc:  # re-raised in the caller's thread
            result["error"] = exc

    # Not a daemon: Python ends daemon threads at exit in the middle of their C++ frames, which aborts
    # the process; an ordinary thread is waited for.
    worker = threading.Thread(target=target, name="pycolmap", daemon=False)
    try:
        worker.start()  # a Ctrl-C can land inside start(), after the thread exists
        while worker.is_alive():
            worker.join(interval)
            if poll is not None:
                poll()
    except KeyboardInterrupt:
        # Wait for pycolmap to wind down before the stage deletes its staging folder. Cancelling
        # feature extraction aborts the process (pycolmap 4.2), so only mapping, which can take
        # minutes, is cancelled; extraction and matching run in short chunks.
        if cancellable:
            token.cancel()
        began.wait(2.0)
        while worker.is_alive():
            try:
                worker.join(0.5)
            except KeyboardInterrupt:
                pass
        raise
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
        _in_thread(lambda _token: pycolmap.undistort_images(out, model_dir, image_dir))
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
