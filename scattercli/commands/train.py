"""`scatter-recon train`."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.common.distributed import DEFAULT_TIMEOUT_S
from pipelines.scene.dataset import DEFAULT_IMAGE_CACHE_MB

from ..options import force_opt, seed_opt, threads_opt, workspace_arg


def _model_names() -> list[str]:
    from pipelines.model.registry import MODELS

    return sorted(MODELS)


@click.command("train")
@workspace_arg()
@click.option("--model", type=click.Choice(_model_names()), default="3dgs", show_default=True,
              help="What to train (see SPEC §4).")
@click.option("--run-name", "--run", "run_name", default=None, metavar="NAME",
              help="Output folder WORK/train/NAME (default: the model name). Under torchrun spell it "
                   "--run-name (torchrun refuses --run as an abbreviation of its --run-path).")
@click.option("--max-steps", type=int, default=None,
              help="Optimiser steps [30000 on CUDA (the 3DGS schedule), 3000 on the CPU].")
@click.option("--max-minutes", type=float, default=None,
              help="Stop after this much training time, with a final checkpoint and evaluation.")
@seed_opt
@click.option("--backend", type=click.Choice(["auto", "cpu", "torch", "cuda"]), default="auto", show_default=True,
              help="Rasterizer: native CPU kernel, plain-torch twin (slow), gsplat on CUDA, or auto.")
@click.option("--downscale", type=int, default=1, show_default=True, help="Divide image size by this.")
@click.option("--checkpoint-every", type=int, default=1000, show_default=True,
              help="Write train/NAME/ckpts/step-*.pt every this many steps (and at the end).")
@click.option("--eval-every", type=int, default=1000, show_default=True,
              help="Test-view PSNR every this many steps (0: only at the end).")
@click.option("--log-every", type=int, default=10, show_default=True, help="metrics.jsonl row every this many steps.")
@click.option("--sh-degree-interval", type=int, default=1000, show_default=True,
              help="Raise the SH degree by one every this many steps (up to 3).")
@click.option("--densify/--no-densify", default=True, show_default=True, help="Adaptive density control.")
@click.option("--refine-start", type=int, default=None, help="First densification after this step [500, scaled].")
@click.option("--refine-stop", type=int, default=None, help="No densification from this step on [15000, scaled].")
@click.option("--refine-every", type=int, default=None, help="Densify every this many steps [100].")
@click.option("--reset-every", type=int, default=None, help="Opacity reset every this many steps [3000, scaled].")
@click.option("--grad-threshold", type=float, default=None, help="View-space gradient to densify [2e-4].")
@click.option("--prune-opacity", type=float, default=None, help="Prune below this opacity [0.005].")
@click.option("--max-gaussians", type=int, default=None,
              help="Stop growing at this many Gaussians (0: no cap) [none on CUDA, 50000 on the CPU].")
@click.option("--learn-background/--fixed-background", default=True, show_default=True,
              help="Learn the background colour (starts at grey) or keep it at grey.")
@click.option("--medium", "medium_kind", type=click.Choice(["fog", "water"]), default=None,
              help="Medium of hybrid models: fog (SPEC §1-2) or water (SeaThru: separate direct and "
                   "back-scatter extinction) [fog].")
@click.option("--medium-grid", type=int, default=None, help="Medium grid nodes per axis [32].")
@click.option("--medium-samples", type=int, default=None, help="Quadrature intervals per ray [32].")
@click.option("--medium-eval", type=click.Choice(["frustum", "gaussian"]), default=None,
              help="Medium per view on a coarse frustum lattice, or K samples to every Gaussian [frustum].")
@click.option("--medium-far", type=float, default=None,
              help="Far bound of the medium, in scene extents (rays that hit nothing end there) [10].")
@click.option("--medium-lr", type=float, default=None, help="Medium learning rate, decayed 10× over the run [5e-4].")
@click.option("--medium-tv", type=float, default=None, help="Weight of the medium's total-variation prior [1e-3].")
@click.option("--medium-init", type=click.Choice(["hazelines", "default"]), default=None,
              help="Start the airlight and extinction from single-image haze-lines, or from defaults [hazelines].")
@click.option("--medium-precision", type=click.Choice(["auto", "bf16", "fp32"]), default=None,
              help="bf16 autocast for the medium branch: on CUDA (auto), everywhere (bf16) or never [auto].")
@click.option("--no-hl", "no_hl", is_flag=True, help="full without the haze-lines colour consistency (ablation).")
@click.option("--no-mf", "no_mf", is_flag=True, help="full without the microflake scattering consistency (ablation).")
@click.option("--no-fr", "no_fr", is_flag=True, help="full without the frequency-aware decoupling (ablation).")
@click.option("--lambda-hl", type=float, default=None, help="Weight of L_HL in full [1.0].")
@click.option("--lambda-mf", type=float, default=None, help="Weight of L_MF in full [0.5].")
@click.option("--lambda-fr", type=float, default=None, help="Weight of L_FR in full [0.1].")
@click.option("--hl-batch", type=int, default=None, help="Haze-line anchors of the rendered view per step [128].")
@click.option("--mf-points", type=int, default=None, help="Medium points per step for L_MF [128].")
@click.option("--fr-cutoff", type=float, default=None, help="L_FR's radial cutoff, cycles per pixel [0.05].")
@click.option("--ray-batch", type=int, default=None,
              help="nerf: rays per step [4096 on CUDA, 512 on the CPU].")
@click.option("--nerf-samples", type=int, default=None, help="nerf: coarse samples per ray [64 on CUDA, 32 on the CPU].")
@click.option("--nerf-fine-samples", type=int, default=None,
              help="nerf: importance samples per ray, 0 for no fine network [128 on CUDA, 32 on the CPU].")
@click.option("--nerf-width", type=int, default=None, help="nerf: MLP width [256 on CUDA, 64 on the CPU].")
@click.option("--nerf-depth", type=int, default=None, help="nerf: MLP layers [8 on CUDA, 4 on the CPU].")
@click.option("--patience", type=int, default=None,
              help="Early stopping: validation checks without improvement before stopping, counted after "
                   "density control; 0 turns it off [5 for runs of 5000+ steps, else 0].")
@click.option("--val-views", type=int, default=2, show_default=True,
              help="Training views held out for the validation loss (when early stopping is on).")
@click.option("--val-every", type=int, default=500, show_default=True, help="Validation loss every this many steps.")
@click.option("--batch-size", type=int, default=1, show_default=True,
              help="Views per optimiser step on each process; the loss is their mean and density control "
                   "counts each view's gradient.")
@click.option("--devices", type=int, default=1, show_default=True,
              help="Train on this many processes (torch.distributed: NCCL, one GPU each, on CUDA; gloo on "
                   "the CPU), started here with torchrun's launcher; each renders batch-size views a step.")
@click.option("--dist-timeout", type=float, default=DEFAULT_TIMEOUT_S, show_default=True,
              help="Seconds a rank waits for the others in a collective before the run stops with an error.")
@click.option("--image-cache-mb", type=float, default=DEFAULT_IMAGE_CACHE_MB, show_default=True,
              help="Decoded photos kept in memory per process; the rest are read from disk again when needed.")
@click.option("--resume", is_flag=True, help="Continue an unfinished run from its newest checkpoint.")
@threads_opt
@force_opt
def command(work: Path, model: str, run_name: str | None, max_steps: int | None, max_minutes: float | None,
            seed: int, backend: str,
            downscale: int, checkpoint_every: int, eval_every: int, log_every: int, sh_degree_interval: int,
            densify: bool, refine_start, refine_stop, refine_every, reset_every, grad_threshold, prune_opacity,
            max_gaussians, learn_background: bool, medium_kind, medium_grid, medium_samples, medium_eval,
            medium_far, medium_lr, medium_tv, medium_init, medium_precision, no_hl: bool, no_mf: bool,
            no_fr: bool, lambda_hl, lambda_mf, lambda_fr, hl_batch, mf_points, fr_cutoff, ray_batch, nerf_samples,
            nerf_fine_samples, nerf_width, nerf_depth, patience, val_views: int, val_every: int,
            batch_size: int, devices: int, dist_timeout: float, image_cache_mb: float, resume: bool,
            num_threads, force: bool) -> None:
    """Train a model on WORK (needs finished `calibrate` and `seed`); outputs in WORK/train/NAME/.

    Without --max-steps a run takes the device's budget: the 3DGS schedule (30k steps) on CUDA, 3000 steps
    and at most 50000 Gaussians on the CPU (minutes on a laptop). Step-counted density-control knobs
    default to the 3DGS schedule (tuned for 30k steps) compressed in proportion for shorter runs; the
    resolved values are recorded in train/NAME/manifest.json.
    Ctrl-C writes a checkpoint and stops; --resume continues exactly where it stopped.

    \b
    Examples:
      scatter-recon train work/ --model 3dgs --max-steps 7000
      scatter-recon train work/ --model hybrid --medium fog --max-steps 7000
      scatter-recon train work/ --model hybrid --medium water --run water-hybrid
      scatter-recon train work/ --model full --medium fog --max-steps 7000
      scatter-recon train work/ --model full --no-mf --run full-no-mf
      scatter-recon train work/ --model nerf --max-steps 3000 --ray-batch 1024
      scatter-recon train work/ --run quick --max-steps 2000 --eval-every 500 --downscale 2
      scatter-recon train work/ --run quick --max-steps 2000 --eval-every 500 --downscale 2 --resume
      scatter-recon train work/ --model full --devices 2            (2 processes, one view each per step)
      torchrun --nproc-per-node 4 -m scattercli train work/ --model full --run-name full-4gpu
    """
    options = dict(locals())  # the parameters above, by name
    from pipelines.train import run

    cfg = config_from_options(**options)  # checks the options before any process starts
    if devices > 1:
        _launch(devices, cfg)
        return
    run(cfg)


def _launch(devices: int, cfg) -> None:
    """``--devices N``: the same command without --devices, as N ranks (torchrun's launcher)."""
    import os

    from pipelines.common.distributed import env_world, launch, strip_option
    from pipelines.common.errors import UserError
    from pipelines.train import training_device

    if env_world()[1] > 1:
        raise UserError("--devices starts the ranks itself; under torchrun leave it out (--nproc-per-node sets them)")
    from pipelines.common.stage import require_done

    for stage in ("calibrate", "seed"):  # what every rank would refuse, said once before any rank starts
        require_done(cfg.work / stage, stage)
    device = training_device(cfg.backend)
    if device.type == "cuda":
        import torch

        if devices > torch.cuda.device_count():
            raise UserError(f"--devices {devices}: only {torch.cuda.device_count()} CUDA device(s) are visible")
    else:  # gloo on the CPU: the cores shared out between the ranks unless --num-threads says otherwise
        os.environ.setdefault("OMP_NUM_THREADS", str(cfg.num_threads or max(1, (os.cpu_count() or 1) // devices)))
    argv = click.get_current_context().meta.get("scatter.argv")
    if argv is None:
        raise UserError("--devices needs the command line it was given (run it as `scatter-recon train ...`)")
    launch(devices, strip_option(argv, "--devices"))


def config_from_options(*, work: Path, model: str, run_name, max_steps, max_minutes, seed, backend, downscale,
                        checkpoint_every, eval_every, log_every, sh_degree_interval, densify, refine_start,
                        refine_stop, refine_every, reset_every, grad_threshold, prune_opacity, max_gaussians,
                        learn_background, medium_kind, medium_grid, medium_samples, medium_eval, medium_far,
                        medium_lr, medium_tv, medium_init, medium_precision, no_hl, no_mf, no_fr, lambda_hl,
                        lambda_mf, lambda_fr, hl_batch, mf_points, fr_cutoff, ray_batch, nerf_samples,
                        nerf_fine_samples, nerf_width, nerf_depth, patience, val_views, val_every, resume,
                        num_threads, force, batch_size=1, devices=1, dist_timeout=DEFAULT_TIMEOUT_S,
                        image_cache_mb=DEFAULT_IMAGE_CACHE_MB):
    """The TrainConfig of train's options (its parameters are the command's, by name), for the command and
    for commands that pass train options on (``bench --train-args``)."""
    from dataclasses import replace

    from pipelines.common.errors import UserError
    from pipelines.model.hybrid import MediumConfig
    from pipelines.model.full import ConsistencyConfig
    from pipelines.model.nerf import nerf_defaults
    from pipelines.model.registry import CONSISTENCY_MODELS, MEDIUM_MODELS, RAY_MODELS
    from pipelines.train import TrainConfig, default_budget, default_densify, training_device

    if devices < 1:
        raise UserError(f"--devices must be at least 1, got {devices}")
    budget = default_budget(backend)
    max_steps = budget.max_steps if max_steps is None else max_steps
    if max_steps < 1:
        raise UserError(f"--max-steps must be at least 1, got {max_steps}")
    knobs = {"refine_start": refine_start, "refine_stop": refine_stop, "refine_every": refine_every,
             "reset_every": reset_every, "grad_threshold": grad_threshold, "prune_opacity": prune_opacity,
             "max_gaussians": budget.max_gaussians if max_gaussians is None else max_gaussians}
    try:
        strategy = replace(default_densify(max_steps), enabled=densify,
                           **{k: v for k, v in knobs.items() if v is not None})
    except ValueError as exc:
        raise UserError(str(exc)) from None
    medium_opts = {"kind": medium_kind, "resolution": medium_grid, "samples": medium_samples,
                   "evaluation": medium_eval, "far_factor": medium_far, "lr": medium_lr, "tv_weight": medium_tv,
                   "init": medium_init, "precision": medium_precision}
    given = {k: v for k, v in medium_opts.items() if v is not None}
    if "lr" in given:
        given["lr_final"] = given["lr"] / 10
    medium = MediumConfig(**given) if model in MEDIUM_MODELS or given else None
    term_opts = {"lambda_hl": lambda_hl, "lambda_mf": lambda_mf, "lambda_fr": lambda_fr, "hl_batch": hl_batch,
                 "mf_points": mf_points, "fr_cutoff": fr_cutoff}
    terms = {k: v for k, v in term_opts.items() if v is not None}
    terms.update({k: False for k, off in (("haze_lines", no_hl), ("microflake", no_mf), ("frequency", no_fr)) if off})
    consistency = ConsistencyConfig(**terms) if model in CONSISTENCY_MODELS or terms else None
    nerf_opts = {"ray_batch": ray_batch, "samples": nerf_samples, "fine_samples": nerf_fine_samples,
                 "width": nerf_width, "depth": nerf_depth}
    given = {k: v for k, v in nerf_opts.items() if v is not None}
    nerf = None
    if given and model not in RAY_MODELS:
        raise UserError(f"--model {model} is not a NeRF; --ray-batch and the --nerf-* options apply to nerf")
    if given:
        nerf = replace(nerf_defaults(training_device(backend).type), **given)
    return TrainConfig(work=work, model=model, medium=medium, consistency=consistency, nerf=nerf, patience=patience,
                    val_views=val_views, val_every=val_every, run_name=run_name, max_steps=max_steps,
                    max_minutes=max_minutes, seed=seed, backend=backend,
                    downscale=downscale, checkpoint_every=checkpoint_every, eval_every=eval_every,
                    log_every=log_every, sh_degree_interval=sh_degree_interval, densify=strategy,
                    learn_background=learn_background, num_threads=num_threads, resume=resume, force=force,
                    batch_size=batch_size, dist_timeout=dist_timeout, image_cache_mb=image_cache_mb)
