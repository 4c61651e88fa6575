"""`scatter-recon calibrate`."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.calibrate import MATCHERS, MAX_FEATURES
from pipelines.scene.mapper import MAPPERS
from pipelines.scene.enhance import METHODS

from ..options import encoding_opt, force_opt, images_arg, output_opt, seed_opt, threads_opt


@click.command("calibrate")
@images_arg
@output_opt("work", "Workspace folder (calibrate/ is written inside it).")
@click.option("--colmap", "colmap_model", type=click.Path(path_type=Path), default=None,
              help="Import this COLMAP model (sparse folder, bin or txt) instead of running SfM.")
@click.option("--llff", type=click.Path(path_type=Path), default=None,
              help="Import LLFF poses (poses_bounds.npy: row i is the i-th image by name); the points are "
                   "triangulated with the poses fixed.")
@click.option("--transforms", type=click.Path(path_type=Path), default=None,
              help="Import a nerfstudio / instant-ngp transforms.json; the points are triangulated with the "
                   "poses fixed.")
@click.option("--frames", "target_frames", type=int, default=None, metavar="N",
              help="A video: choose about N frames (the overlap threshold bisected) [frames where the overlap "
                   "with the last kept one falls below 0.8].")
@click.option("--every", "every_s", type=float, default=None, metavar="SECONDS",
              help="A video: one frame per SECONDS instead, the sharpest of each window.")
@click.option("--matcher", type=click.Choice(MATCHERS), default="auto", show_default=True,
              help="auto: sequential (a window of 10 plus loop closure by retrieval) when the names form a "
                   "numeric run or neighbouring photos are far more alike than distant ones; exhaustive "
                   "otherwise. The choice and its reason go in report.json.")
@click.option("--mapper", type=click.Choice(MAPPERS), default="auto", show_default=True,
              help="auto: the incremental mapper, and where it splits the photos into several models, the "
                   "global mapper (GLOMAP) with the largest model's camera, kept when it registers more and "
                   "agrees with it on the photos both have. The choice and its reason go in report.json.")
@click.option("--enhance", type=click.Choice(METHODS), default="auto",
              show_default=True,
              help="Enhance the photos for feature extraction only (training sees the originals): white "
                   "balance over the set, CLAHE on lightness, or haze-lines dehazing; auto decides per "
                   "photo from its colour cast and contrast. none: plain pycolmap SIFT.")
@click.option("--max-features", type=int, default=MAX_FEATURES, show_default=True,
              help="SIFT features per image (COLMAP's default is 8192); matching is quadratic in it.")
@click.option("--second-pass/--no-second-pass", default=True, show_default=True,
              help="Retry images that did not register with every feature SIFT found for them (extracted once, "
                   "with the first pass's), or permissive SIFT where there were no more.")
@click.option("--fast", is_flag=True,
              help="Run matching and the mapper on every core: quicker, but two runs no longer give identical poses.")
@click.option("--camera-model", default="SIMPLE_RADIAL", show_default=True, help="COLMAP camera model for SfM.")
@click.option("--single-camera/--camera-per-image", default=True, show_default=True,
              help="One shared camera for all photos, or one per photo.")
@click.option("--max-image-size", type=int, default=1600, show_default=True,
              help="Longest side for feature extraction (-1: full size).")
@click.option("--mask", type=click.Path(path_type=Path), default=None,
              help="Folder of feature masks, <image name>.png, black = ignore (e.g. burned-in timestamps).")
@click.option("--overlay-mask/--no-overlay-mask", default=True, show_default=True,
              help="Find burnt-in overlays (a timestamp, a logo: pixels that stay still while the scene "
                   "moves) and keep SIFT off them. --mask wins where given.")
@click.option("--skip-bad", is_flag=True, help="Skip unreadable images with a warning instead of failing.")
@click.option("--min-registered", type=float, default=0.5, show_default=True,
              help="Fail unless at least this fraction of the images registers.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="SIFT and matching on the CPU or CUDA; auto uses CUDA where pycolmap was built with it.")
@encoding_opt
@seed_opt
@force_opt
@threads_opt
def command(images: Path, work: Path, colmap_model: Path | None, llff: Path | None, transforms: Path | None,
            target_frames: int | None, every_s: float | None, matcher: str, mapper: str, camera_model: str,
            single_camera: bool, max_image_size: int, mask: Path | None, skip_bad: bool,
            min_registered: float, device: str, seed: int, force: bool, num_threads: int | None, enhance: str,
            max_features: int, second_pass: bool, fast: bool, overlay_mask: bool, encoding: str) -> None:
    """Camera poses for the photos in IMAGES, written to WORK/calibrate/.

    IMAGES is a folder of photos, a folder of camera RAW files (.dng .cr2 .nef .arw .raf .rw2 .orf:
    decoded to linear light, stored as sRGB-encoded PNGs in WORK/developed/), or a video file, whose
    sharp frames are chosen closer together where the view changes fast (WORK/frames/; report.json lists
    every kept frame, its time and why it was kept).

    Runs pycolmap in-process (SIFT, matching, incremental or global mapping), keeps the largest model and
    undistorts it to PINHOLE; or, with --colmap, imports an existing model. Murky or hazy photos are
    enhanced for feature extraction (--enhance), and the same photos and --seed give the same poses.

    \b
    Examples:
      scatter-recon calibrate photos/ -o work/
      scatter-recon calibrate photos/ -o work/ --colmap photos/../sparse/0
      scatter-recon calibrate scene/images_4 -o work/ --llff scene/poses_bounds.npy
      scatter-recon calibrate scene/images -o work/ --transforms scene/transforms.json
      scatter-recon calibrate photos/ -o work/ --matcher sequential --mask masks/
      scatter-recon calibrate dive/ -o work/ --enhance wb
      scatter-recon calibrate dive.mp4 -o work/ --frames 80
    """
    from pipelines.calibrate import CalibrateConfig, run

    run(CalibrateConfig(images=images, work=work, colmap=colmap_model, llff=llff, transforms=transforms,
                        frames=target_frames, every=every_s, matcher=matcher, mapper=mapper,
                        camera_model=camera_model, single_camera=single_camera,
                        max_image_size=max_image_size, mask=mask, skip_bad=skip_bad,
                        overlay="auto" if overlay_mask else "off",
                        min_registered=min_registered, seed=seed, device=device, force=force,
                        enhance=enhance, max_features=max_features, second_pass=second_pass, fast=fast,
                        num_threads=-1 if num_threads is None else num_threads, encoding=encoding))
