"""What a train run is asked to do: the budget, `TrainConfig`, its resolution and checks, and its record.

The record is the resolved config as the manifest and every checkpoint hold it (``comparable_config``);
``config_from_record`` reads one back for render, eval and bench. A model's own options are one block,
``model_options``, that its spec (``pipelines.model.registry``) builds, checks and reads back.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch

from ..common.distributed import DEFAULT_TIMEOUT_S, env_world
from ..common.errors import UserError
from ..common.stage import comparable_config as stage_comparable_config
from ..model.base import ModelOptions, ModelSpec
from ..model.gaussians import GaussianLearningRates
from ..model.registry import get_spec
from ..model.strategy import DensifyConfig
from ..raster.api import BACKENDS, gsplat_available
from ..scene.dataset import DEFAULT_IMAGE_CACHE_MB

# Beyond the stages' common list: options that change where a run resumes or what it keeps on disk.
# The number of ranks is not in the config at all (a run resumes with any number); the collective timeout
# and the image cache change how long and in how much memory a run takes, never its numbers.
_NOT_COMPARED = frozenset({"resume", "fail_at_step", "keep_checkpoints", "dist_timeout", "image_cache_mb"})
EARLY_STOP_MIN_STEPS = 5000  # early stopping is on by default from this many steps


@dataclass(frozen=True)
class Budget:
    """What a run does when the user names no --max-steps / --max-gaussians."""

    max_steps: int
    max_gaussians: int  # 0: no cap


# CUDA: the 3DGS schedule. CPU: a tenth of it, the density-control schedule compressed with it, and a cap on
# the Gaussians (at 85k the 2-core rate falls under 10 it/s). Measured on a synth fog scene that is not a
# sample (200×150, 30 views, density 0.15, seed 3; docs/results.md "How long it runs"), 2 cores: 3dgs 8.1 min
# (40k Gaussians, test PSNR 33.9 dB), hybrid 11.0 min (33k, 34.2 dB).
BUDGETS = {"cuda": Budget(max_steps=30_000, max_gaussians=0), "cpu": Budget(max_steps=3_000, max_gaussians=50_000)}


def training_device(backend: str) -> torch.device:
    """CUDA for --backend cuda (an error without it) and for auto when CUDA and gsplat are there."""
    cuda_ready = torch.cuda.is_available() and gsplat_available()
    if backend == "cuda" and not cuda_ready:
        what = "no CUDA device is visible" if not torch.cuda.is_available() else "gsplat is not installed"
        raise UserError(f"--backend cuda: {what} (pip install -c constraints.txt -e '.[cuda]' on a CUDA machine)")
    return torch.device("cuda" if backend == "cuda" or (backend == "auto" and cuda_ready) else "cpu")


def default_budget(backend: str = "auto") -> Budget:
    """The step budget and Gaussian cap for the device ``backend`` trains on."""
    return BUDGETS["cuda" if training_device(backend).type == "cuda" else "cpu"]


PHOTO_SPACES = ("encoded", "linear")


@dataclass
class TrainConfig:
    work: Path
    model: str = "3dgs"
    run_name: str | None = None  # None: the model name
    max_steps: int | None = None  # None: the device's budget (default_budget: 30k on CUDA, 3k on the CPU)
    max_minutes: float | None = None  # stop at this much training time (a final checkpoint and evaluation)
    seed: int = 0
    backend: str = "auto"
    downscale: int = 1
    checkpoint_every: int = 1000
    eval_every: int = 1000  # 0: evaluate on the test split only at the end
    log_every: int = 10
    sh_degree_interval: int = 1000
    max_sh_degree: int = 3
    densify: DensifyConfig | None = None  # None: the 3DGS defaults scaled to max_steps
    learning_rates: GaussianLearningRates = field(default_factory=GaussianLearningRates)
    background: tuple[float, float, float] = (0.5, 0.5, 0.5)  # initial value when learned
    # Where the photometric loss compares render and photo (SPEC §1a): "encoded" (both through the photos'
    # transfer curve, as the files store them; dark surfaces weigh as much as bright ones) or "linear"
    # (linear light, where the render is made). The same for scenes stored in linear light.
    photo_space: str = "encoded"
    learn_background: bool = True
    # The model's own options: an instance of its spec's options dataclass (None: the spec's defaults for
    # the training device; always None for a model without options).
    model_options: ModelOptions | None = None
    # Early stopping: stop when the validation loss (photometric, over ``val_views`` training views held
    # out of training) has not improved for ``patience`` checks in a row, counted once density control is
    # over. None: 5 for runs of at least 5000 steps, off (0) for shorter ones.
    patience: int | None = None
    val_views: int = 2
    val_every: int = 500
    keep_checkpoints: int = 3  # newest checkpoints kept on disk (0: all)
    num_threads: int | None = None
    # Views per optimiser step on each process (the loss is their mean; the global batch is batch_size ×
    # the number of ranks). 1: one view per step, as 3DGS.
    batch_size: int = 1
    dist_timeout: float = DEFAULT_TIMEOUT_S  # seconds a collective waits for the other ranks
    image_cache_mb: float = DEFAULT_IMAGE_CACHE_MB  # decoded photos kept per process (LazyImages)
    resume: bool = False
    force: bool = False
    fail_at_step: int | None = None  # test hook: the loss is made NaN at this step


def default_densify(max_steps: int) -> DensifyConfig:
    return DensifyConfig().scaled_to(max_steps)


def sh_degree_at(step: int, interval: int, max_degree: int) -> int:
    """0 for steps 1..interval, then one more band every ``interval`` steps, up to ``max_degree``."""
    return min(max_degree, (step - 1) // interval)


def model_spec(name: str) -> ModelSpec:
    try:
        return get_spec(name)
    except KeyError as exc:
        raise UserError(exc.args[0]) from None


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill in defaults that depend on other fields and check ranges (UserError on bad values)."""
    spec = model_spec(cfg.model)
    if cfg.max_steps is None or cfg.densify is None:
        budget = default_budget(cfg.backend)
        steps = cfg.max_steps if cfg.max_steps is not None else budget.max_steps
        densify = cfg.densify
        if densify is None:
            densify = replace(default_densify(steps), max_gaussians=budget.max_gaussians)
        cfg = replace(cfg, max_steps=steps, densify=densify)
    if cfg.max_minutes is not None and not cfg.max_minutes > 0:
        raise UserError(f"--max-minutes must be positive, got {cfg.max_minutes}")
    for name in ("max_steps", "checkpoint_every", "log_every", "sh_degree_interval", "downscale"):
        if getattr(cfg, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(cfg, name)}")
    if cfg.batch_size < 1:
        raise UserError(f"--batch-size must be at least 1, got {cfg.batch_size}")
    if not cfg.dist_timeout > 0:
        raise UserError(f"--dist-timeout must be positive, got {cfg.dist_timeout}")
    if cfg.image_cache_mb < 0:
        raise UserError(f"--image-cache-mb must be ≥ 0, got {cfg.image_cache_mb}")
    if spec.trains_on_rays and (cfg.batch_size > 1 or env_world()[1] > 1):
        raise UserError(f"--model {spec.name} draws each step's rays across all training views; --batch-size and "
                        "several processes apply to the models that render one view a step")
    if cfg.eval_every < 0:
        raise UserError(f"--eval-every must be ≥ 0, got {cfg.eval_every}")
    if not 0 <= cfg.max_sh_degree <= 3:
        raise UserError(f"SH degree must be 0..3, got {cfg.max_sh_degree}")
    if cfg.backend not in BACKENDS:
        raise UserError(f"unknown backend {cfg.backend!r}")
    if cfg.photo_space not in PHOTO_SPACES:
        raise UserError(f"unknown --photo-space {cfg.photo_space!r}; choose {' or '.join(PHOTO_SPACES)}")
    run_name = cfg.run_name or cfg.model
    if not run_name.replace("-", "").replace("_", "").replace(".", "").isalnum() or run_name.startswith("."):
        raise UserError(f"--run-name must be a plain folder name (letters, digits, - _ .), got {run_name!r}")
    densify = cfg.densify
    if not spec.has_gaussians and densify.enabled:  # no Gaussians: nothing to densify (recorded as off)
        densify = replace(densify, enabled=False)
    patience = cfg.patience if cfg.patience is not None else (5 if cfg.max_steps >= EARLY_STOP_MIN_STEPS else 0)
    if patience < 0:
        raise UserError(f"--patience must be ≥ 0, got {patience}")
    if patience and (cfg.val_views < 1 or cfg.val_every < 1):
        raise UserError(f"early stopping needs --val-views ≥ 1 and --val-every ≥ 1, got {cfg.val_views} and "
                        f"{cfg.val_every}")
    return replace(cfg, run_name=run_name, densify=densify, model_options=resolve_options(spec, cfg),
                   patience=patience, background=tuple(float(c) for c in cfg.background))


def resolve_options(spec: ModelSpec, cfg: TrainConfig) -> ModelOptions | None:
    """The model's options: the given ones (of its spec's type) or its defaults for the device, checked."""
    options = cfg.model_options
    if spec.options is None:
        if options is not None:
            raise UserError(f"--model {spec.name} takes no model options, got {type(options).__name__}")
        return None
    if options is None:
        options = spec.default_options(training_device(cfg.backend).type)
    elif type(options) is not spec.options:
        raise UserError(f"--model {spec.name} takes {spec.options.__name__}, got {type(options).__name__}")
    try:
        options.check()
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return options


def comparable_config(cfg: TrainConfig) -> dict[str, Any]:
    """The record of a resolved config: what the manifest and the checkpoints hold and what decides whether
    a run is up to date or can be resumed."""
    return stage_comparable_config(cfg, also_ignore=_NOT_COMPARED)


# the per-model blocks of records written before model_options (merged, in this order, into it)
_LEGACY_BLOCKS = ("medium", "consistency", "nerf")


def upgrade_record(config: dict[str, Any]) -> dict[str, Any]:
    """A train config record in today's layout. Records of earlier versions had one block per kind of model
    option (``medium``, ``consistency``, ``nerf``: merged into ``model_options``, which `full` holds flat) and,
    before --batch-size, took one view per step."""
    if not isinstance(config, dict):
        return config
    out = {"batch_size": 1, **config}
    if "model_options" not in out and any(key in out for key in _LEGACY_BLOCKS):
        blocks = [out.pop(key) for key in _LEGACY_BLOCKS if key in out]
        merged = {k: v for block in blocks if block is not None for k, v in block.items()}
        out["model_options"] = merged or None
    return out


def config_from_record(record: dict[str, Any], work: Path) -> TrainConfig:
    """The TrainConfig of a run in ``work`` from its manifest's ``config`` (JSON types, nested dataclasses)."""
    raw = upgrade_record(dict(record))
    names = {f.name for f in fields(TrainConfig)}
    kwargs = {k: v for k, v in raw.items() if k in names}
    kwargs["work"] = Path(work)
    spec = model_spec(kwargs.get("model", TrainConfig.model))
    try:
        kwargs["model_options"] = spec.options_from_record(kwargs.get("model_options"))
    except (TypeError, ValueError) as exc:
        raise UserError(f"the run's record does not fit this version's model {spec.name} ({exc})", work) from None
    if kwargs.get("densify") is not None:
        kwargs["densify"] = DensifyConfig(**kwargs["densify"])
    if kwargs.get("learning_rates") is not None:
        kwargs["learning_rates"] = GaussianLearningRates(**kwargs["learning_rates"])
    if kwargs.get("background") is not None:
        kwargs["background"] = tuple(kwargs["background"])
    return TrainConfig(**kwargs)
