"""`scatter-recon train`.

The loop's options are written here once; each model's options come from its spec
(`pipelines.model.registry`): every field of its options dataclass that has a ``--flag`` becomes an option
of this command, with the models that take it and their defaults in its help. A flag given for a model that
does not take it is a one-line error.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import click

from pipelines.common.distributed import DEFAULT_TIMEOUT_S
from pipelines.model.base import Flag
from pipelines.model.registry import SPECS
from pipelines.scene.dataset import DEFAULT_IMAGE_CACHE_MB

from ..options import backend_opt, force_opt, seed_opt, threads_opt, workspace_arg


# ---- the models' options, generated from their specs ----
@dataclass
class ModelFlag:
    """One command-line option that one or more models take."""

    flag: Flag
    param: str  # click's parameter name
    fields: dict[str, str] = field(default_factory=dict)  # model name → the options field it sets


def _model_flags() -> dict[str, ModelFlag]:
    table: dict[str, ModelFlag] = {}
    for name, spec in SPECS.items():
        for field_name, flag in spec.flags():
            entry = table.setdefault(flag.name, ModelFlag(flag, flag.name.lstrip("-").replace("-", "_")))
            entry.fields[name] = field_name
    return table


MODEL_FLAGS = _model_flags()


def _text(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _defaults_text(flag: ModelFlag) -> str:
    """The default of a flag's field per model and device, as the help shows it ("[32]", "[4096 on CUDA, 512
    on the CPU]", "[full: 1, toy: 2]")."""
    per_model = {}
    for model, name in flag.fields.items():
        spec = SPECS[model]
        cuda, cpu = (getattr(spec.default_options(device), name) for device in ("cuda", "cpu"))
        per_model[model] = _text(cuda) if cuda == cpu else f"{_text(cuda)} on CUDA, {_text(cpu)} on the CPU"
    if len(set(per_model.values())) == 1:
        return f"[{next(iter(per_model.values()))}]"
    return "[" + ", ".join(f"{model}: {text}" for model, text in per_model.items()) + "]"


def _click_option(flag: ModelFlag) -> click.Option:
    models = ", ".join(flag.fields)
    help_text = f"{models}: {flag.flag.help}"
    if flag.flag.sets is not None:
        return click.Option([flag.flag.name, flag.param], is_flag=True, default=False, help=help_text)
    spec = SPECS[next(iter(flag.fields))]
    example = getattr(spec.default_options("cpu"), flag.fields[spec.name])
    kind = click.Choice(flag.flag.choices) if flag.flag.choices else type(example)
    return click.Option([flag.flag.name, flag.param], type=kind, default=None,
                        help=f"{help_text} {_defaults_text(flag)}")


def model_options(command):
    """Add every model's flags to ``command`` (after its own options, before --help)."""
    command.params.extend(_click_option(flag) for flag in MODEL_FLAGS.values())
    return command


def model_option_argv(tcfg) -> list[str]:
    """`train` arguments that give ``tcfg.model_options``: each flag whose field differs from the model's
    defaults on the training device, and a model's medium (bench passes its configs on as command lines)."""
    from pipelines.train.config import model_spec, training_device

    options = tcfg.model_options
    if options is None:
        return []
    spec = model_spec(tcfg.model)
    defaults = spec.default_options(training_device(tcfg.backend).type)
    argv: list[str] = []
    for entry in MODEL_FLAGS.values():
        name = entry.fields.get(tcfg.model)
        if name is None:
            continue
        value = getattr(options, name)
        if entry.flag.sets is not None:
            argv += [entry.flag.name] if value == entry.flag.sets and value != getattr(defaults, name) else []
        elif value != getattr(defaults, name) or entry.flag.name == "--medium":
            argv += [entry.flag.name, str(value)]
    return argv


def _given_model_options(model: str, params: dict[str, Any]) -> dict[str, Any]:
    """The model options given on the command line, by field; a UserError for a flag the model does not take."""
    from pipelines.common.errors import UserError

    given = {}
    for entry in MODEL_FLAGS.values():
        value = params.get(entry.param)
        if value is None or (entry.flag.sets is not None and value is False):
            continue
        if model not in entry.fields:
            raise UserError(f"--model {model} does not take {entry.flag.name} (it applies to "
                            f"{', '.join(entry.fields)})")
        given[entry.fields[model]] = entry.flag.sets if entry.flag.sets is not None else value
    return given


@model_options
@click.command("train")
@workspace_arg()
@click.option("--model", type=click.Choice(sorted(SPECS)), default="3dgs", show_default=True,
              help="What to train: " + "; ".join(f"{name}, {spec.summary}" for name, spec in SPECS.items()) + ".")
@click.option("--run-name", "--run", "run_name", default=None, metavar="NAME",
              help="Output folder WORK/train/NAME (default: the model name). Under torchrun spell it "
                   "--run-name (torchrun refuses --run as an abbreviation of its --run-path).")
@click.option("--max-steps", type=int, default=None,
              help="Optimiser steps [30000 on CUDA (the 3DGS schedule), 3000 on the CPU].")
@click.option("--max-minutes", type=float, default=None,
              help="Stop after this much training time, with a final checkpoint and evaluation.")
@seed_opt
@backend_opt()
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
              help="Learn the background colour (starts at grey) or keep it at grey (3dgs, nerf).")
@click.option("--photo-space", type=click.Choice(["encoded", "linear"]), default="encoded", show_default=True,
              help="Where the photometric loss compares render and photo: encoded (through the photos' sRGB "
                   "curve, as the files hold them) or linear light. The same for scenes stored in linear light.")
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
def command(**params: Any) -> None:
    """Train a model on WORK (needs finished `calibrate` and `seed`); outputs in WORK/train/NAME/.

    Without --max-steps a run takes the device's budget: the 3DGS schedule (30k steps) on CUDA, 3000 steps
    and at most 50000 Gaussians on the CPU (minutes on a laptop). Step-counted density-control knobs
    default to the 3DGS schedule (tuned for 30k steps) compressed in proportion for shorter runs; the
    resolved values are recorded in train/NAME/manifest.json. The options after --force belong to the
    models named at the start of their help.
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
    from pipelines.train.loop import run

    cfg = config_from_options(params)  # checks the options before any process starts
    if params["devices"] > 1:
        _launch(params["devices"], cfg)
        return
    run(cfg)


def _launch(devices: int, cfg) -> None:
    """``--devices N``: the same command without --devices, as N ranks (torchrun's launcher)."""
    import os

    from pipelines.common.distributed import env_world, launch, strip_option
    from pipelines.common.errors import UserError
    from pipelines.common.stage import require_done
    from pipelines.train.config import training_device

    if env_world()[1] > 1:
        raise UserError("--devices starts the ranks itself; under torchrun leave it out (--nproc-per-node sets them)")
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


# TrainConfig fields that train's options of the same name set as they are
_PLAIN = ("work", "model", "run_name", "max_minutes", "seed", "backend", "downscale", "checkpoint_every",
          "eval_every", "log_every", "sh_degree_interval", "learn_background", "photo_space", "patience", "val_views", "val_every",
          "batch_size", "dist_timeout", "image_cache_mb", "resume", "num_threads", "force")
_DENSIFY = ("refine_start", "refine_stop", "refine_every", "reset_every", "grad_threshold", "prune_opacity")


def config_from_options(params: dict[str, Any]):
    """The TrainConfig of train's options (``params`` by name, as click parses them), for the command and for
    commands that pass train options on (``bench --train-args``)."""
    from dataclasses import replace

    from pipelines.common.errors import UserError
    from pipelines.train.config import TrainConfig, default_budget, default_densify, model_spec, training_device

    if params.get("devices", 1) < 1:
        raise UserError(f"--devices must be at least 1, got {params['devices']}")
    budget = default_budget(params["backend"])
    max_steps = budget.max_steps if params["max_steps"] is None else params["max_steps"]
    if max_steps < 1:
        raise UserError(f"--max-steps must be at least 1, got {max_steps}")
    knobs = {k: params[k] for k in _DENSIFY if params[k] is not None}
    knobs["max_gaussians"] = budget.max_gaussians if params["max_gaussians"] is None else params["max_gaussians"]
    try:
        strategy = replace(default_densify(max_steps), enabled=params["densify"], **knobs)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    model = params["model"]
    given = _given_model_options(model, params)
    options = None
    if given:
        options = model_spec(model).default_options(training_device(params["backend"]).type).updated(given)
    known = {f.name for f in fields(TrainConfig)}
    plain = {k: params[k] for k in _PLAIN if k in known and k in params}
    return TrainConfig(**plain, max_steps=max_steps, densify=strategy, model_options=options)
