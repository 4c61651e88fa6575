"""Structure from motion with pycolmap, the pieces `calibrate` drives: SIFT extraction with settings for
the photos' contrast, exhaustive or sequential matching with loop closure by retrieval (`sequence`),
incremental mapping, and a second pass with permissive settings for the images that did not register.

Every call runs pycolmap in a worker thread (`colmap.in_worker`) so that progress bars move and Ctrl-C is
heard; progress comes from calling pycolmap on chunks of images and pairs.
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.console import info, progress
from ..common.errors import UserError
from . import colmap, sequence


@dataclass(frozen=True)
class SfmOptions:
    """What the SfM calls need of calibrate's config (calibrate records the config itself)."""

    images: Path  # the folder SIFT reads names from (and the mapper's image path)
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = True
    max_image_size: int = 1600
    mask: Path | None = None
    max_features: int = 2048
    matcher: str = "auto"
    fast: bool = False
    seed: int = 0
    num_threads: int = -1


# ---- determinism ----
#
# Determinism: COLMAP numbers images in the order its extraction threads finish, so two runs gave
# different image ids, hence different pair order, initial pair and poses. An ordering pass inserts every
# image first, single-threaded in name order, at a 32-pixel size with one feature (a fraction of a
# second), and clears those features; the real extraction then fills the existing rows with whatever
# thread count. Every RANSAC and mapper seed is set from --seed, as is each worker thread's generator,
# and the matcher and the mapper, bundle adjustment included, run on one thread unless --fast.

SEQUENCE_WINDOW = 10      # sequential matching: each frame with the next 10 (COLMAP's default overlap)
LOOP_PAIRS_PER_IMAGE = 5  # loop closure: each frame with its 5 most similar frames beyond the window
LOW_CONTRAST_PEAK = 0.002  # SIFT peak threshold for low-contrast photos (COLMAP's default is 0.02 / 3)
SECOND_PASS_PEAK = 0.001


def sift_options(cfg: SfmOptions, profile: str, device):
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


def sift_record(extraction, profile: str) -> dict:
    sift = extraction.sift
    return {"profile": profile, "max_num_features": int(sift.max_num_features),
            "peak_threshold": round(float(sift.peak_threshold), 6),
            "estimate_affine_shape": bool(sift.estimate_affine_shape),
            "domain_size_pooling": bool(sift.domain_size_pooling), "max_image_size": int(extraction.max_image_size)}


def registered_names(rec) -> list[str]:
    return sorted(im.name for im in rec.images.values() if colmap.is_registered(im))


def largest(models: dict):
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def model_sizes(models: dict) -> list[int]:
    """The image counts of a mapper's models, largest first (the report's form)."""
    return sorted((m.num_reg_images() for m in models.values()), reverse=True)


def reader_options(cfg: SfmOptions):
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    if cfg.mask is not None:
        reader.mask_path = str(cfg.mask)
    return reader


def camera_mode(cfg: SfmOptions):
    import pycolmap

    return pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.PER_IMAGE


def insert_in_order(cfg: SfmOptions, names: list[str], image_dir: Path, database: Path) -> None:
    """Create every image row (and its camera) in name order, without features (see the note above)."""
    import pycolmap

    ordering = pycolmap.FeatureExtractionOptions()
    ordering.max_image_size = 32
    ordering.num_threads = 1
    ordering.sift.max_num_features = 1
    colmap.in_worker(lambda token: pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=camera_mode(cfg), reader_options=reader_options(cfg),
        extraction_options=ordering, device=pycolmap.Device.cpu, cancellation_token=token))
    with colmap.open_database(database) as db:
        db.clear_keypoints()
        db.clear_descriptors()
        ids = {im.name: im.image_id for im in db.read_all_images()}
    if [ids.get(n) for n in names] != sorted(ids.values()) or len(ids) != len(names):
        raise UserError(f"feature extraction read {len(ids)} of {len(names)} images", cfg.images)


def chunks(items: list, parts: int, minimum: int) -> list[list]:
    size = max(minimum, -(-len(items) // parts))
    return [items[i : i + size] for i in range(0, len(items), size)]


# Progress comes from calling pycolmap on chunks, never from reading the database while it writes:
# COLMAP aborts the process ("SQLite error: database is locked") when a reader holds the file as it
# commits. Six to twelve calls cost about 1 s over one (71 beer frames: 15.9 s against 14.9-15.7 s).


def extract(cfg: SfmOptions, names: list[str], image_dir: Path, database: Path, extraction, device,
             label: str) -> None:
    """SIFT into the existing image rows, a few chunks of images per call so that the bar moves."""
    import pycolmap

    with progress() as bar:
        task = bar.add_task(label, total=len(names))
        for part in chunks(names, 6, 8):
            colmap.in_worker(lambda token, part=part: pycolmap.extract_features(
                database, image_dir, image_names=part, camera_mode=camera_mode(cfg),
                reader_options=reader_options(cfg), extraction_options=extraction, device=device,
                cancellation_token=token))
            bar.advance(task, len(part))
    with colmap.open_database(database) as db:
        wanted = set(names)
        missing = sum(1 for im in db.read_all_images() if im.name in wanted and not db.exists_keypoints(im.image_id))
    if missing:
        raise UserError(f"feature extraction failed on {missing} of {len(names)} image(s)", cfg.images)


# ---- features decided once ----
#
# Each image is read by SIFT once, at the larger of --max-features and SECOND_PASS_FEATURES, into a store
# (a database of its own); the first pass's database gets the strongest --max-features of each image by
# scale, and a second pass takes the rest from the store instead of extracting again. The subset is the
# one SIFT itself keeps at the smaller cap: COLMAP's SIFT keeps whole scale levels, from the coarsest
# down, until their count first exceeds the cap, and writes them finest level first, each level in raster
# order. So the smaller extraction is a suffix of the larger one that starts where a level starts, a jump
# from the bottom of the image back to its top (checked equal, keypoints and descriptors, to separate
# extractions at 2048 on the 38 pool-turn, 71 beer and 4 underwater-single frames). The covariant detector
# (affine shape or domain-size pooling: the low-contrast profile) caps inside VLFeat by peak strength,
# which the stored rows do not keep; its rows run coarsest first, and the first pass reads the first
# --max-features of them (a subset of what a separate extraction at the cap gives, not the same one).


def covariant(extraction) -> bool:
    """Whether these options run VLFeat's covariant detector (COLMAP's choice: affine shape or DSP)."""
    return bool(extraction.sift.estimate_affine_shape or extraction.sift.domain_size_pooling)


def first_pass_rows(keypoints: np.ndarray, cap: int, height: int, coarse_first: bool) -> slice:
    """The rows of one image's stored keypoints ([N, 4 or 6], COLMAP's order) that an extraction capped at
    ``cap`` features would keep (see the note above); ``height`` is the image's height in keypoint pixels."""
    n = len(keypoints)
    if n == 0:
        return slice(0, 0)
    xy = keypoints[:, :2]
    # A feature with several orientations is several adjacent rows at one location; the cap counts features.
    new = np.ones(n, dtype=bool)
    new[1:] = np.any(xy[1:] != xy[:-1], axis=1)
    if coarse_first:
        starts = np.flatnonzero(new)
        return slice(0, int(starts[cap]) if len(starts) > cap else n)
    level_starts = np.concatenate([[0], np.flatnonzero(np.diff(xy[:, 1]) < -0.25 * height) + 1, [n]])
    count = 0
    for begin, end in zip(level_starts[-2::-1], level_starts[:0:-1]):
        count += int(new[begin:end].sum())
        if count > cap:
            return slice(int(begin), n)
    return slice(0, n)


def write_first_pass(store: Path, database: Path, names: list[str], cap: int, coarse_first: bool) -> dict[str, int]:
    """Copy each image's first-pass subset from the store into ``database`` (same image ids: both were made
    by ``insert_in_order``); returns, per image, how many stored rows the first pass left out."""
    left_out = {}
    with colmap.open_database(store) as src, colmap.open_database(database) as dst:
        images = {im.name: im for im in src.read_all_images()}
        heights = {cam.camera_id: cam.height for cam in src.read_all_cameras()}
        for name in names:
            image = images[name]
            keypoints = np.asarray(src.read_keypoints(image.image_id))
            rows = first_pass_rows(keypoints, cap, heights[image.camera_id], coarse_first)
            descriptors = src.read_descriptors(image.image_id)
            descriptors.data = np.ascontiguousarray(np.asarray(descriptors.data)[rows])
            dst.write_keypoints(image.image_id, np.ascontiguousarray(keypoints[rows]))
            dst.write_descriptors(image.image_id, descriptors)
            left_out[name] = len(keypoints) - (rows.stop - rows.start)
    return left_out


def match_options(cfg: SfmOptions, device, guided: bool):
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    # One matching thread unless --fast: with two, one CI run in about thirty gave poses 0.3 % of the scene
    # radius apart from the same photos (a murky 20-view scene; 24 local runs, loaded or not, all agreed),
    # and COLMAP's maintainers call only single-threaded matching deterministic.
    matching.num_threads = cfg.num_threads if cfg.fast else 1
    matching.use_gpu = device == pycolmap.Device.cuda
    matching.guided_matching = guided
    return matching


def verification_options(cfg: SfmOptions, permissive: bool = False):
    import pycolmap

    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = cfg.seed
    if permissive:
        verification.min_num_inliers = 10
    return verification


def choose_matcher(cfg: SfmOptions, names: list[str], similarity) -> dict:
    """exhaustive or sequential, and why (auto: a numeric run of names or neighbours far more alike)."""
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


def bag_of_words_similarity(names: list[str], database: Path, seed: int) -> np.ndarray:
    with colmap.open_database(database) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        descriptors = [np.asarray(db.read_descriptors(ids[n]).data) for n in names]
    return sequence.similarity_matrix(descriptors, seed=seed)


def image_pairs(choice: dict, names: list[str], similarity) -> list[tuple[str, str]]:
    """The image pairs to match: all of them, or the sequence window plus retrieved loop closures."""
    n = len(names)
    if choice["used"] == "exhaustive":
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    window = sequence.sequential_pairs(n, SEQUENCE_WINDOW)
    loops = sequence.loop_pairs(similarity(), LOOP_PAIRS_PER_IMAGE, SEQUENCE_WINDOW + 1)
    choice.update(window=SEQUENCE_WINDOW, loop_closure_pairs=len(loops - window))
    return [(names[i], names[j]) for i, j in sorted(window | loops)]


def match(database: Path, names: list[str], pairs: list[tuple[str, str]], matching, device, staging: Path,
           label: str, verification, seed: int) -> None:
    """Match and verify the given pairs (pairs already in the database are skipped by COLMAP)."""
    import pycolmap

    pairs_file = staging / ".pairs.txt"
    with progress() as bar:
        task = bar.add_task(label, total=len(pairs))
        for part in chunks(pairs, 12, 64):
            pairs_file.write_text("".join(f"{a} {b}\n" for a, b in part))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = pairs_file
            colmap.in_worker(lambda token, pairing=pairing: pycolmap.match_image_pairs(
                database, matching_options=matching, pairing_options=pairing, verification_options=verification,
                device=device, cancellation_token=token), seed=seed)
            bar.advance(task, len(part))
    pairs_file.unlink()


def mapping_options(cfg: SfmOptions, device, permissive: bool = False):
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


def map_images(cfg: SfmOptions, database: Path, out: Path, n_images: int, device, input_path: Path | None = None,
         permissive: bool = False, label: str = "incremental mapping", max_runtime_s: float | None = None) -> dict:
    import pycolmap

    out.mkdir(parents=True)
    options = mapping_options(cfg, device, permissive)
    if max_runtime_s is not None:
        options.max_runtime_seconds = max(1, int(np.ceil(max_runtime_s)))
    registered = {"n": 0}

    def next_image() -> None:  # called by the mapper (its thread) before each new image is registered
        registered["n"] += 1

    with progress() as bar:
        task = bar.add_task(f"{label} (images tried)", total=n_images)
        models = colmap.in_worker(
            lambda token: pycolmap.incremental_mapping(
                database, cfg.images, out, options=options, input_path=str(input_path or ""),
                next_image_callback=next_image, cancellation_token=token),
            lambda: bar.update(task, completed=min(registered["n"], n_images)), seed=cfg.seed, cancellable=True)
        bar.update(task, completed=n_images)
    return models or {}


# ---- the second pass: features by need ----
#
# The first pass matches at most --max-features (2048) per image: enough where the photos have texture at
# every scale, and it keeps matching cheap. The cap drops the finest scales first, so on a repetitive
# texture (a tiled pool floor) the features kept are the coarse, look-alike ones, and frames drop out or
# split off into a second model. The second pass gives the images that did not make the largest model, and
# the registered images they share most matches with (their neighbours), every feature the store holds
# for them (COLMAP's 8192; extracted once, with the first pass's), or permissive SIFT where the store has no
# more than the first pass used; it re-matches the first pass's pairs that touch them, and maps again,
# within a time budget.

SECOND_PASS_FEATURES = 8192  # COLMAP's default cap
NEIGHBOURS_PER_IMAGE = 5     # registered images given more features with each one that did not register
MIN_RAW_MATCHES = 15         # an image with fewer raw matches than this to every other image cannot be helped
MIN_BUDGET_S = 30.0          # the second pass gets as long as the first took, but at least this


@dataclass
class SecondPass:
    """What the second pass did, for the report."""

    tried: list[str]          # images that had not made the largest model and were worth trying
    neighbours: list[str]     # registered images given more features with them
    more_features: list[str]  # every stored feature (up to SECOND_PASS_FEATURES, the first pass's SIFT)
    permissive: list[str]     # re-extracted with permissive SIFT (the store held no more than the first pass)
    budget_s: float
    skipped: str | None = None
    budget_hit: bool = False  # a mapper stopped at the budget: then the poses depend on the machine's speed
    models: list[int] | None = None  # image counts of the models the second mapping built
    joined: int = 0                  # images of smaller models registered into the largest by the join

    def record(self) -> dict:
        return {"tried": len(self.tried), "neighbours": len(self.neighbours),
                "more_features": len(self.more_features), "permissive_sift": len(self.permissive),
                "features": SECOND_PASS_FEATURES, "budget_s": round(self.budget_s, 1),
                "budget_hit": self.budget_hit, "skipped": self.skipped, "models": self.models, "joined": self.joined}


def _first_pass_evidence(database: Path):
    """Image ids by name, and raw match counts per pair of names."""
    import pycolmap

    with colmap.open_database(database) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        by_id = {v: k for k, v in ids.items()}
        raw = {}
        pair_ids, matches = db.read_all_matches()
        for pair_id, m in zip(pair_ids, matches):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            raw[tuple(sorted((by_id[a], by_id[b])))] = len(m)
    return ids, raw


def plan_second_pass(names: list[str], missing: list[str], left_out: dict[str, int], raw: dict,
                     have_model: bool, budget_s: float) -> SecondPass:
    """Which images get more features and how (pure: from the first pass's counts; ``left_out``: the stored
    features per image that the first pass did not use)."""
    registered_set = set(names) - set(missing)
    partners: dict[str, list[tuple[int, str]]] = {n: [] for n in names}
    for (a, b), count in raw.items():
        partners[a].append((count, b))
        partners[b].append((count, a))
    if have_model:
        tried = [m for m in missing if max((c for c, _ in partners[m]), default=0) >= MIN_RAW_MATCHES]
    else:
        tried = list(missing)  # nothing registered: everything is worth one more try
    if not tried:
        best = max((c for m in missing for c, _ in partners[m]), default=0)
        return SecondPass([], [], [], [], budget_s, skipped=(
            f"skipped: none of the {len(missing)} image(s) that did not register has {MIN_RAW_MATCHES} raw "
            f"matches with any other image (at most {best}); more features would not connect them"))
    neighbours: set[str] = set()
    for m in tried:
        ranked = sorted(((c, n) for c, n in partners[m] if n in registered_set and c >= MIN_RAW_MATCHES),
                        key=lambda t: (-t[0], t[1]))
        neighbours.update(n for _, n in ranked[:NEIGHBOURS_PER_IMAGE])
    order = {n: i for i, n in enumerate(names)}
    redo = sorted(set(tried) | neighbours, key=order.__getitem__)
    # The cap limited an image when the store holds features the first pass left out. The others already
    # had all that SIFT finds at those settings: they get a lower threshold instead.
    more = [n for n in redo if left_out[n] > 0]
    permissive = [n for n in redo if n not in more]
    return SecondPass(tried, sorted(neighbours, key=order.__getitem__), more, permissive, budget_s)


def second_pass(cfg: SfmOptions, names: list[str], missing: list[str], feature_dir: Path, database: Path,
                store: Path, left_out: dict[str, int], model_dir: Path | None, sfm_dir: Path, device,
                first_pairs: list[tuple[str, str]], profile: str, first_pass_s: float):
    """Features by need for the images that did not make the largest model, then mapping again.

    A fresh database keeps every other image's features and the matches among them (same ids, by the
    ordering pass). The images chosen by ``plan_second_pass`` get all their stored features (``store``,
    ``left_out``: see ``write_first_pass``) or permissive ones; the first pass's pairs
    that touch them are matched again (guided where the features are few); the mapper starts over,
    and when it still ends with several models the images of the smaller ones are registered into the
    largest with looser thresholds (the join). Returns (the new model, or None if it is no better; the
    SecondPass record).
    """
    import time

    import pycolmap

    start = time.perf_counter()
    budget = max(MIN_BUDGET_S, first_pass_s)
    ids, raw = _first_pass_evidence(database)
    plan = plan_second_pass(names, missing, left_out, raw, model_dir is not None, budget)
    if plan.skipped:
        info(f"calibrate: second pass {plan.skipped}")
        return None, plan
    redo = plan.more_features + plan.permissive
    info(f"calibrate: {len(missing)} image(s) not in the largest model; second pass gives more features to {len(redo)} "
         f"({len(plan.tried)} of them and {len(plan.neighbours)} registered neighbours), budget {budget:.0f} s")
    second_db = sfm_dir / "database2.db"
    insert_in_order(cfg, names, feature_dir, second_db)
    keep = set(names) - set(redo)
    with colmap.open_database(database) as old, colmap.open_database(second_db) as new:
        new_ids = {im.name: im.image_id for im in new.read_all_images()}
        if ids != new_ids:
            return None, plan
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
    if plan.more_features:  # everything the store holds for them: no second extraction
        write_first_pass(store, second_db, plan.more_features, cap=2**31 - 1, coarse_first=False)
    wide = dataclasses.replace(cfg, max_features=max(cfg.max_features, SECOND_PASS_FEATURES))
    if plan.permissive:
        extract(wide, plan.permissive, feature_dir, second_db, sift_options(wide, "permissive", device), device,
                "extract features (second pass, permissive)")
    touched = set(redo)
    pairs = [p for p in first_pairs if p[0] in touched or p[1] in touched]
    loose = set(plan.permissive)
    strict_pairs = [p for p in pairs if not (p[0] in loose or p[1] in loose)]
    loose_pairs = [p for p in pairs if p[0] in loose or p[1] in loose]
    # Guided matching pays where features are few (the permissive images); with 8192 a side it is ten times
    # slower on the CPU than plain matching (reef6: 53 s against 5 s for a dozen pairs).
    for chosen, permissive in ((strict_pairs, False), (loose_pairs, True)):
        if chosen:
            match(second_db, names, chosen, match_options(cfg, device, guided=permissive or profile != "default"),
                  device, sfm_dir, "match (second pass)", verification_options(cfg, permissive=permissive), cfg.seed)

    def remaining() -> float:
        return budget - (time.perf_counter() - start)

    def bounded_map(out: Path, **kwargs) -> dict:
        allowed = max(5.0, remaining())
        began = time.perf_counter()
        result = map_images(cfg, second_db, out, len(names), device, max_runtime_s=allowed, **kwargs)
        plan.budget_hit |= time.perf_counter() - began >= allowed - 0.5
        return result

    models = bounded_map(sfm_dir / "pass2", permissive=bool(loose), label="mapping (second pass)")
    if not models:
        return None, plan
    plan.models = model_sizes(models)
    best = largest(models)
    if best.num_reg_images() < len(names) and remaining() > 5.0:
        # The join: the images the new model lacks, those of the smaller models included, registered into it.
        join_in = sfm_dir / "join_in"
        join_in.mkdir()
        best.write(str(join_in))
        before = best.num_reg_images()
        joined = bounded_map(sfm_dir / "join", input_path=join_in, permissive=True, label="joining models")
        if joined and largest(joined).num_reg_images() > before:
            best = largest(joined)
            plan.joined = best.num_reg_images() - before
    before = pycolmap.Reconstruction(str(model_dir)).num_reg_images() if model_dir is not None else 0
    if best.num_reg_images() <= before:
        return None, plan
    shutil.move(str(second_db), database)
    return best, plan
