"""`scatter-recon run`: calibrate → seed → train → render → eval in one command."""

from __future__ import annotations

import importlib
import shlex
import time
from pathlib import Path

import click

from ..options import backend_opt, encoding_opt, images_arg, medium_opt, output_opt, seed_opt

PARTIAL_LIMIT = 0.9  # run stops when calibrate registers fewer photos than this, unless --allow-partial


def _stage_args(option: str):
    return click.option(f"--{option}-args", f"{option}_args", default="", metavar='"OPTIONS"',
                        help=f"More options for `{option}`, quoted as one string (see `scatter-recon {option} -h`).")


@click.command("run")
@images_arg
@output_opt("work", "Workspace folder.")
@click.option("--colmap", "colmap_model", type=click.Path(path_type=Path), default=None,
              help="Import this COLMAP model instead of running SfM (as calibrate --colmap).")
@click.option("--llff", type=click.Path(path_type=Path), default=None,
              help="Import LLFF poses_bounds.npy instead of running SfM (as calibrate --llff).")
@click.option("--transforms", type=click.Path(path_type=Path), default=None,
              help="Import a nerfstudio transforms.json instead of running SfM (as calibrate --transforms).")
@click.option("--video-frames", type=int, default=None, metavar="N",
              help="IMAGES is a video: choose about N of its frames (calibrate --frames; --frames here is the "
                   "rendered video's length).")
@click.option("--every", "every_s", type=float, default=None, metavar="SECONDS",
              help="IMAGES is a video: one frame per SECONDS (as calibrate --every).")
@click.option("--model", default="full", show_default=True, help="What to train (as train --model).")
@medium_opt("Medium of the models that have one (as train --medium) [fog].")
@click.option("--run", "run_name", default=None, metavar="NAME", help="Run name (default: the model name).")
@click.option("--max-steps", type=int, default=None,
              help="Training steps [the device's budget: 30000 on CUDA, 3000 on the CPU].")
@click.option("--max-minutes", type=float, default=None, help="Stop training after this many minutes.")
@click.option("--downscale", type=int, default=None, help="Train on images divided by this [1].")
@backend_opt("Rasterizer for train, render and eval: native CPU kernel, plain-torch twin (slow), gsplat on "
             "CUDA, or auto (CUDA when present).")
@seed_opt
@click.option("--path", "camera_path", type=click.Choice(["orbit", "interp", "none"]), default="orbit",
              show_default=True, help="Video camera path of render.")
@click.option("--frames", type=int, default=None, help="Frames of the video [120].")
@click.option("--gt", "gt_dir", type=click.Path(path_type=Path), default=None,
              help="Ground truth for eval [gt/ beside IMAGES when there is one].")
@encoding_opt
@click.option("--allow-partial", is_flag=True,
              help=f"Go on when calibrate registers fewer than {PARTIAL_LIMIT:.0%} of the photos (train on those "
                   "it registered) instead of stopping.")
@_stage_args("calibrate")
@_stage_args("seed")
@_stage_args("train")
@_stage_args("render")
@_stage_args("eval")
@click.pass_context
def command(ctx: click.Context, images: Path, work: Path, colmap_model: Path | None, llff: Path | None,
            transforms: Path | None, video_frames: int | None, every_s: float | None, model: str, medium_kind,
            run_name: str | None, max_steps: int | None, max_minutes: float | None, downscale: int | None,
            backend: str, seed: int, camera_path: str, frames: int | None, gt_dir: Path | None,
            encoding: str, allow_partial: bool, calibrate_args: str, seed_args: str, train_args: str, render_args: str, eval_args: str) -> None:
    """Photos in IMAGES to an evaluated reconstruction in WORK: calibrate, seed, train, render and eval.
    IMAGES may also be a video file or a folder of camera RAW files (see `scatter-recon calibrate -h`).

    Every stage is skipped when it is already done with the same inputs and options, and an interrupted
    training run resumes from its last checkpoint, so the same command picks up where it stopped. Any
    option of a stage goes through its --STAGE-args string. Ends with a summary table and the path of
    eval/NAME/report.html.

    \b
    Examples:
      scatter-recon run photos/ -o work/
      scatter-recon run photos/ -o work/ --model hybrid --medium water --max-minutes 10
      scatter-recon run dive.mp4 -o work/ --video-frames 80 --medium water
      scatter-recon run scene/images -o work/ --colmap scene/sparse/0 --train-args "--lambda-hl 2 --no-mf"
    """
    from pipelines.common.console import console
    from pipelines.common.stage import read_manifest

    name = run_name or model
    calibrate = [str(images), "-o", str(work), *_given(("--colmap", colmap_model), ("--llff", llff),
                                                       ("--transforms", transforms), ("--frames", video_frames),
                                                       ("--every", every_s)), "--seed", str(seed),
                 "--encoding", encoding, *shlex.split(calibrate_args)]
    seed_cmd = [str(work), *shlex.split(seed_args)]
    train = [str(work), "--model", model, "--run", name, "--seed", str(seed), "--backend", backend,
             *_given(("--medium", medium_kind), ("--max-steps", max_steps), ("--max-minutes", max_minutes),
                     ("--downscale", downscale)),
             *shlex.split(train_args)]
    previous = read_manifest(work / "train" / name) or {}
    if previous.get("status") in ("running", "interrupted") and "--force" not in train:
        train.append("--resume")
    render = [str(work), "--run", name, "--path", camera_path, "--backend", backend, *_given(("--frames", frames)),
              *shlex.split(render_args)]
    evaluate = [str(work), "--run", name, "--backend", backend, *_given(("--gt", gt_dir)), *shlex.split(eval_args)]

    stages = [("calibrate", calibrate, work / "calibrate"), ("seed", seed_cmd, work / "seed"),
              ("train", train, work / "train" / name), ("render", render, work / "render" / name),
              ("eval", evaluate, work / "eval" / name)]
    done = []
    for stage, args, out in stages:
        t0 = time.time()
        sub = importlib.import_module(f"scattercli.commands.{stage}").command
        with sub.make_context(f"scatter-recon {stage}", args, parent=ctx) as sub_ctx:
            sub.invoke(sub_ctx)
        manifest_path = out / "manifest.json"
        ran = manifest_path.exists() and manifest_path.stat().st_mtime >= t0
        done.append((stage, "ran" if ran else "up to date", time.time() - t0, out))
        if stage == "calibrate" and not allow_partial:
            check_registration(out)
    _summary(console, done, work / "eval" / name)



def check_registration(calibrate_dir: Path) -> None:
    """A one-line UserError when calibrate kept a model of fewer than PARTIAL_LIMIT of the photos: the count,
    the models' sizes and the report's reasons."""
    import json

    from pipelines.common.errors import UserError

    report_path = calibrate_dir / "report.json"
    report = json.loads(report_path.read_text(encoding="utf-8"))
    registered, total = report["registered"], report["total"]
    if total == 0 or registered / total >= PARTIAL_LIMIT:
        return
    models = report.get("models", {})
    parts = [f"models {models['first_pass']}" if models.get("first_pass") else None,
             f"second pass models {models['second_pass']}" if models.get("second_pass") else None,
             f"mapper: {report['mapper']['reason']}" if report.get("mapper") else None,
             f"second pass: {report['second_pass']}" if isinstance(report.get("second_pass"), str) else None]
    details = "; ".join(p for p in parts if p)
    raise UserError(f"calibrate registered only {registered} of {total} photos ({registered / total:.0%} < "
                    f"{PARTIAL_LIMIT:.0%}){': ' + details if details else ''}. Stopping before training on part "
                    "of the scene; --allow-partial goes on with the photos registered", report_path)


def _given(*pairs: tuple[str, object]) -> list[str]:
    """``FLAG VALUE`` for each (flag, value) whose value was given (not None)."""
    return [part for flag, value in pairs if value is not None for part in (flag, str(value))]


def _summary(console, done, eval_dir: Path) -> None:
    import json

    from rich.table import Table

    table = Table(title="scatter-recon run", show_lines=False)
    for column in ("stage", "status", "seconds", "output"):
        table.add_column(column)
    for stage, status, seconds, out in done:
        table.add_row(stage, status, f"{seconds:.1f}", str(out))
    console.print(table)
    metrics_path = eval_dir / "metrics.json"
    if metrics_path.exists():
        from pipelines.io.report import format_value

        metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
        keys = [k for k in ("psnr", "ssim", "lpips", "delta_psnr", "color_var", "depth_var", "gt_clean_psnr",
                            "gt_depth_absrel", "airlight_err") if metrics.get(k) is not None]
        scores = Table(title=f"eval ({metrics.get('run')}, step {metrics.get('step')})")
        for key in keys:
            scores.add_column(key)
        scores.add_row(*(format_value(k, metrics[k]) for k in keys))
        console.print(scores)
    console.print(f"report: {eval_dir / 'report.html'}", highlight=False, soft_wrap=True)
