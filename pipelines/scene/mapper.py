"""The mapper of `calibrate`: incremental, global, or chosen by measurement.

The incremental mapper is the most accurate where it chains every image (pool-turn, 38 real frames:
8.2 cm path error against GLOMAP's 21.0 cm from the same matches), but a turn in place gives it nothing
to triangulate, so the views after the turn cannot be registered and start a second model. GLOMAP
(pycolmap.global_mapping) averages the rotations of every verified pair first and so keeps a turn in
one model; on pool-turn it is accurate only with the intrinsics held at the incremental model's
(10.2 cm; 21.0 with its own estimate, focal prior or not). `auto` runs the incremental mapper, and
when it splits the images into several models, GLOMAP with the largest model's camera held fixed; the
global model is kept when it registers more images and its camera centres agree with the incremental
model's on the images both have (RMS after a similarity, within AGREEMENT of the incremental model's
radius: pool-turn's global model is 2.7 % off with the camera held, 15.7 % with its own), and with
each of the other incremental models of MIN_CHECKED images or more on theirs (a piece joined in the wrong
place agrees with the largest model and not with its own).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..common.console import progress
from . import colmap
from .sfm import SfmOptions, largest, map_images, model_sizes

MAPPERS = ("auto", "incremental", "global")
AGREEMENT = 0.05
MIN_CHECKED = 3  # incremental models of at least this many images are checked against the global one


def global_options(cfg: SfmOptions, device, camera_fixed: bool):
    import pycolmap

    options = pycolmap.GlobalPipelineOptions()
    options.random_seed = cfg.seed
    options.mapper.random_seed = cfg.seed
    options.mapper.rotation_averaging.random_seed = cfg.seed
    options.mapper.global_positioning.random_seed = cfg.seed
    options.mapper.global_positioning.use_gpu = device == pycolmap.Device.cuda
    options.mapper.bundle_adjustment.ceres.use_gpu = device == pycolmap.Device.cuda
    if not cfg.fast:  # one thread, as the incremental mapper (see mapping_options)
        options.num_threads = 1
        options.mapper.num_threads = 1
    if camera_fixed:
        options.mapper.bundle_adjustment.refine_focal_length = False
        options.mapper.bundle_adjustment.refine_extra_params = False
    return options


def global_map(cfg: SfmOptions, database: Path, out: Path, device, camera_from=None) -> dict:
    """GLOMAP on a copy of ``database``; with ``camera_from`` (a reconstruction), its cameras as priors held
    fixed through the global bundle adjustment."""
    import pycolmap

    out.mkdir(parents=True)
    copy = out / "database.db"
    shutil.copy(database, copy)
    if camera_from is not None:
        with colmap.open_database(copy) as db:
            for camera in db.read_all_cameras():
                known = camera_from.cameras[camera.camera_id] if camera.camera_id in camera_from.cameras else None
                if known is not None and known.model == camera.model:
                    camera.params = known.params
                    camera.has_prior_focal_length = True
                    db.update_camera(camera)
    options = global_options(cfg, device, camera_fixed=camera_from is not None)
    (out / "models").mkdir()
    with progress() as bar:
        bar.add_task("global mapping (rotation averaging, positions, bundle adjustment)", total=None)
        models = colmap.in_worker(lambda token: pycolmap.global_mapping(copy, cfg.images, out / "models",
                                                                        options=options), seed=cfg.seed)
    copy.unlink()
    return models or {}


def agreement(rec, reference) -> tuple[float, int]:
    """RMS camera-centre distance of ``rec`` from ``reference`` on the images both register, after a
    similarity alignment, over ``reference``'s radius; and how many images that is."""
    mine, theirs = colmap.camera_centers(rec), colmap.camera_centers(reference)
    common = set(mine) & set(theirs)
    if len(common) < 3:
        return float("inf"), len(common)
    radius = colmap.scene_normalization(np.array([theirs[n] for n in common]))["radius"]
    err = colmap.centre_alignment_errors(mine, theirs, radius)  # it compares the names both have
    return float(np.sqrt(np.mean(err**2))), len(common)


def choose_model(cfg: SfmOptions, mapper: str, database: Path, out: Path, n_images: int, device) -> tuple[dict, object, dict]:
    """Map the first pass's database with the mapper asked for: (the incremental mapper's models, or {}
    for global; the model kept, or None; the record for the report)."""
    if mapper == "global":
        models = global_map(cfg, database, out / "global", device)
        best = largest(models) if models else None
        return {}, best, {"requested": "global", "used": "global", "reason": "asked for",
                          "models": model_sizes(models)}
    models = map_images(cfg, database, out / "pass1", n_images, device)
    best = largest(models) if models else None
    record = {"requested": mapper, "used": "incremental"}
    if mapper == "incremental":
        return models, best, record | {"reason": "asked for"}
    if best is None or len(models) < 2:
        reason = ("one model" if best is not None and best.num_reg_images() == n_images else
                  "no split to mend: the images it lacks are in no model (features by need may help)")
        return models, best, record | {"reason": f"incremental: {reason}"}
    sizes = model_sizes(models)
    glob = global_map(cfg, database, out / "global", device, camera_from=best)
    candidate = largest(glob) if glob else None
    tried = {"models": model_sizes(glob)}
    if candidate is None or candidate.num_reg_images() <= best.num_reg_images():
        return models, best, record | {"global": tried, "reason": (
            f"incremental split {sizes}; the global mapper registered no more "
            f"({candidate.num_reg_images() if candidate is not None else 0})")}
    off, common = agreement(candidate, best)
    tried |= {"agreement_rms": round(off, 4), "common_images": common, "limit": AGREEMENT}
    if off > AGREEMENT:
        return models, best, record | {"global": tried, "reason": (
            f"incremental split {sizes}; the global model ({candidate.num_reg_images()} images) disagrees with "
            f"the largest on {common} shared images ({off:.1%} of its radius > {AGREEMENT:.0%})")}
    # The smaller models too: where the global mapper joins a piece in the wrong place, only that piece's own
    # model shows it (every 4th-ish pool-turn frame chosen by overlap: 18 % off on the 3-image model, 2.1 % on
    # the largest, and a path 50 cm off; a reprojection error does not show it, 0.57 px).
    others = [(agreement(candidate, m), m.num_reg_images()) for m in models.values()
              if m is not best and m.num_reg_images() >= MIN_CHECKED]
    tried["agreement_other_models"] = [{"images": n, "agreement_rms": round(o, 4), "common_images": c}
                                       for (o, c), n in others]
    worst = max(others, key=lambda item: item[0][0], default=None)
    if worst is not None and worst[0][0] > AGREEMENT:
        (o, c), n = worst
        return models, best, record | {"global": tried, "reason": (
            f"incremental split {sizes}; the global model ({candidate.num_reg_images()} images) disagrees with "
            f"the model of {n} on {c} shared images ({o:.1%} of its radius > {AGREEMENT:.0%})")}
    return models, candidate, record | {"used": "global", "global": tried, "reason": (
        f"incremental split {sizes}; the global mapper with its camera held registered "
        f"{candidate.num_reg_images()} in one model, {off:.1%} of the radius from the largest on {common} shared images")}
