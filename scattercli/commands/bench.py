"""`scatter-recon bench`: the paper's tables on one scene."""

from __future__ import annotations

import shlex
from pathlib import Path

import click

from ..options import backend_opt, medium_opt, output_opt, seed_opt, threads_opt
from . import train as train_command

_SET_BY_BENCH = ("--model", "--run", "--run-name", "--devices")  # bench trains in its own process


def train_argv(tcfg) -> list[str]:
    """`scatter-recon train` arguments that give the fields a bench sets in its TrainConfig."""
    argv = [str(tcfg.work), "--model", tcfg.model, "--run", tcfg.run_name, "--seed", str(tcfg.seed),
            "--backend", tcfg.backend, "--downscale", str(tcfg.downscale)]
    if tcfg.max_steps is not None:
        argv += ["--max-steps", str(tcfg.max_steps)]
    argv += train_command.model_option_argv(tcfg)
    if tcfg.num_threads:
        argv += ["--num-threads", str(tcfg.num_threads)]
    if tcfg.resume:
        argv.append("--resume")
    return argv


def train_options(train_args: str):
    """``--train-args`` as a bench ``train_options``: a function from the bench's TrainConfig of a model to
    the one `scatter-recon train` makes of the same options followed by ``train_args`` (which therefore win
    where both set an option): train's own parser reads them and its `config_from_options` builds the config."""
    from pipelines.common.errors import UserError

    extra = shlex.split(train_args)
    for flag in _SET_BY_BENCH:
        if any(arg == flag or arg.startswith(flag + "=") for arg in extra):
            raise UserError(f"--train-args cannot set {flag}: bench sets it for each model")

    def options(tcfg):
        argv = train_argv(tcfg)
        if "--force" in extra and "--resume" in argv:
            argv.remove("--resume")
        with train_command.command.make_context("scatter-recon train", argv + extra) as ctx:
            return train_command.config_from_options(ctx.params)

    return options


@click.command("bench")
@click.argument("scene", type=click.Path(path_type=Path), metavar="SCENE")
@output_opt("work", "Workspace folder; the tables are written into it.")
@click.option("--models", default=None, metavar="KEY,KEY,...",
              help="Bench models, from nerf, 3dgs, hybrid, full, full-no-hl, full-no-mf, full-no-fr, "
                   "full-no-mv, full-paper-hl [all nine that this build can train].")
@click.option("--steps", type=int, default=None,
              help="Training steps of every model [train's budget: 30000 on CUDA, 3000 on the CPU].")
@seed_opt
@medium_opt("Medium of the models that have one [water for a synth underwater scene, else fog].")
@backend_opt()
@click.option("--downscale", type=int, default=1, show_default=True, help="Train on images divided by this.")
@click.option("--gt", "gt_dir", type=click.Path(path_type=Path), default=None,
              help="Ground truth for eval [SCENE/gt when the poses were imported from SCENE/sparse/0].")
@click.option("--lpips/--no-lpips", default=True, show_default=True, help="Compute LPIPS (AlexNet).")
@click.option("--path", "camera_path", type=click.Choice(["orbit", "interp", "none"]), default="none",
              show_default=True, help="Video camera path of render (none: test views only, faster).")
@click.option("--frames", type=int, default=120, show_default=True, help="Frames of the video.")
@click.option("--train-args", default="", metavar='"OPTIONS"',
              help="More options for every model's `train`, quoted as one string (see `scatter-recon train -h`).")
@threads_opt
def command(scene: Path, work: Path, models: str | None, steps: int | None, seed: int,
            medium_kind: str | None, backend: str, downscale: int, gt_dir: Path | None, lpips: bool,
            camera_path: str, frames: int, train_args: str, num_threads: int | None) -> None:
    """Train, render and evaluate every model of the paper's tables on SCENE into OUT, then write the tables.

    SCENE is a scene folder (images/, and optionally sparse/0 with its own poses, which are imported, and
    gt/ with ground truth, the layout of sample_data/fog) or a folder of photos (SfM). OUT is a normal
    workspace: calibrate and seed once, then train/KEY, render/KEY and eval/KEY per model, all with the
    same seed and steps. Into OUT go table1.md (rendering quality), table2.md (cross-view consistency),
    table3.md (ablations), table_gt.md (with ground truth), table_cost.md (time, Gaussians, FPS),
    tables.json (all of them as data) and report.html. Every stage is skipped when it is up to date, so
    running again with one more model trains only that one.

    \b
    Examples:
      scatter-recon bench sample_data/fog -o work/bench-fog
      scatter-recon bench sample_data/underwater -o work/bench-water --medium water --steps 3000
      scatter-recon bench sample_data/fog -o work/bench-fog --models 3dgs,hybrid,full --steps 2000
      scatter-recon bench photos/ -o work/bench --models hybrid,full --train-args "--eval-every 0"
    """
    from pipelines.bench import BenchConfig, run

    names = None if models is None else tuple(m for m in models.split(","))
    options = train_options(train_args) if train_args.strip() else None
    run(BenchConfig(scene=scene, work=work, models=names, steps=steps, seed=seed, medium=medium_kind,
                    backend=backend, downscale=downscale, gt=gt_dir, lpips=lpips, path=camera_path, frames=frames,
                    num_threads=num_threads, train_options=options, train_args=train_args))
