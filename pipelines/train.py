"""Stage `train`: optimise a model (``--model``) against the calibrated photos.

Writes ``WORK/train/<run>/``:

    manifest.json       status "running" while training, "done" at the end (inputs, config, outputs)
    ckpts/step-XXXXXXXXX.pt   checkpoints every ``checkpoint_every`` steps and at the end
    metrics.jsonl       one JSON object per logged step (step, loss, num_gaussians, ... test_psnr)
    point_cloud.ply     the final Gaussians in the 3DGS layout

Unlike one-shot stages, training writes in place so that it can be resumed: ``resume`` continues from
the newest checkpoint; with the same config, on the CPU, the result is bitwise the run that was never
stopped (the checkpoint holds parameters, Adam moments, the lr schedule, the density-control state and
every RNG). Steps count from 1; step s is the s-th optimiser update.

One step: pick a training view (a shuffled pass over the train split, as 3DGS), render it, loss
0.8·L1 + 0.2·(1 − SSIM) plus the model's own terms (``model.regularizers(render, view)`` gives each as
weight and value: the loss adds weight × value, metrics.jsonl logs the value), backward, density
statistics, Adam step, then refine / opacity reset when the schedule says so. The SH degree starts at 0
and rises by one every ``sh_degree_interval`` steps. The loop knows no model by name: a model learns its
training views through ``model.attach`` and adds its logged values (``model.log_values``) and files
(``model.artifacts``, e.g. ``medium.json``) through the model interface.

Batches and ranks: a step draws ``batch_size`` × ranks views from the sampler (the same draw on every rank);
each rank renders its ``batch_size`` of them one at a time, adding the gradient of loss / (views in the
step). The gradients, the density statistics and the model's per-view caches are then summed (merged) over
the ranks (``common.distributed``: gloo on the CPU, NCCL on CUDA, under torchrun or ``--devices N``), so
that every rank takes the same step and holds the same parameters. Rank 0 alone writes; the number of
ranks is not part of the config, so a checkpoint resumes with any number.

Early stopping (``patience`` > 0, by default from 5000 steps on): ``val_views`` training views are held out
of training, and the run stops, as if finished, when their photometric loss has not improved for
``patience`` checks after density control; the manifest's result records where and why.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import __version__
from .common import atomic
from .common.checkpoint import (
    checkpoint_name, global_rng_states, latest_checkpoint, load_checkpoint, prune_checkpoints, save_checkpoint,
    set_global_rng_states,
)
from .common.console import console, info, progress
from .common.distributed import (
    DEFAULT_TIMEOUT_S, World, all_reduce_gradients, broadcast_parameters, env_world, init_world,
)
from .common.errors import UserError
from .common.stage import MANIFEST, hash_inputs, read_manifest, require_done
from .common.stage import comparable_config as stage_comparable_config
from .model.hybrid import MediumConfig
from .model.full import ConsistencyConfig
from .model.nerf import NerfConfig, nerf_defaults
from .model.registry import (
    CONSISTENCY_MODELS, MEDIUM_MODELS, MODELS, RAY_MODELS, GaussianLearningRates, camera_from_view, scene_extent,
)
from .model.strategy import DensifyConfig, DensityStrategy
from .scene.dataset import DEFAULT_IMAGE_CACHE_MB
from .scene.rays import RaySampler

METRICS = "metrics.jsonl"
POINT_CLOUD = "point_cloud.ply"
CKPT_DIR = "ckpts"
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
# sample (200×150, 30 views, density 0.15, seed 3; README "How long it runs"), 2 cores: 3dgs 8.1 min (40k
# Gaussians, test PSNR 33.9 dB), hybrid 11.0 min (33k, 34.2 dB).
BUDGETS = {"cuda": Budget(max_steps=30_000, max_gaussians=0), "cpu": Budget(max_steps=3_000, max_gaussians=50_000)}


def default_budget(backend: str = "auto") -> Budget:
    """The step budget and Gaussian cap for the device ``backend`` trains on."""
    return BUDGETS["cuda" if training_device(backend).type == "cuda" else "cpu"]


class TrainingInterrupted(UserError):
    """Ctrl-C: a checkpoint was written; exit status 130 like any interrupted command."""

    exit_code = 130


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
    learn_background: bool = True
    medium: MediumConfig | None = None  # the medium branch of hybrid models (None: the defaults for them)
    consistency: ConsistencyConfig | None = None  # the terms of `full` (None: the defaults for it)
    nerf: NerfConfig | None = None  # the options of `nerf` (None: its defaults for the training device)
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


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill in defaults that depend on other fields and check ranges (UserError on bad values)."""
    if cfg.model not in MODELS:
        raise UserError(f"unknown model {cfg.model!r}; choose one of {', '.join(sorted(MODELS))}")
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
    if cfg.model in RAY_MODELS and (cfg.batch_size > 1 or env_world()[1] > 1):
        raise UserError("--model nerf draws each step's rays across all training views (--ray-batch sets how "
                        "many); --batch-size and several processes apply to the Gaussian models")
    if cfg.eval_every < 0:
        raise UserError(f"--eval-every must be ≥ 0, got {cfg.eval_every}")
    if not 0 <= cfg.max_sh_degree <= 3:
        raise UserError(f"SH degree must be 0..3, got {cfg.max_sh_degree}")
    if cfg.backend not in ("auto", "cpu", "torch", "cuda"):
        raise UserError(f"unknown backend {cfg.backend!r}")
    run_name = cfg.run_name or cfg.model
    if not run_name.replace("-", "").replace("_", "").replace(".", "").isalnum() or run_name.startswith("."):
        raise UserError(f"--run-name must be a plain folder name (letters, digits, - _ .), got {run_name!r}")
    densify = cfg.densify
    medium = _model_options(cfg.model, cfg.medium, MEDIUM_MODELS, MediumConfig, "has no medium; the medium options")
    consistency = _model_options(cfg.model, cfg.consistency, CONSISTENCY_MODELS, ConsistencyConfig,
                                 "has no consistency terms; --no-hl/--no-mf/--no-fr and the λs")
    nerf = _model_options(cfg.model, cfg.nerf, RAY_MODELS, lambda: nerf_defaults(training_device(cfg.backend).type),
                          "is not a NeRF; --ray-batch and the --nerf-* options")
    if cfg.model in RAY_MODELS and densify.enabled:  # no Gaussians: nothing to densify (recorded as off)
        densify = replace(densify, enabled=False)
    patience = cfg.patience if cfg.patience is not None else (5 if cfg.max_steps >= EARLY_STOP_MIN_STEPS else 0)
    if patience < 0:
        raise UserError(f"--patience must be ≥ 0, got {patience}")
    if patience and (cfg.val_views < 1 or cfg.val_every < 1):
        raise UserError(f"early stopping needs --val-views ≥ 1 and --val-every ≥ 1, got {cfg.val_views} and "
                        f"{cfg.val_every}")
    return replace(cfg, run_name=run_name, densify=densify, medium=medium, consistency=consistency, nerf=nerf,
                   patience=patience, background=tuple(float(c) for c in cfg.background))


def _model_options(model: str, options, models: frozenset, default, refusal: str):
    """The options block of the models that take it (its defaults when not given, checked); given for
    another model, a UserError."""
    if model in models:
        options = options if options is not None else default()
        try:
            options.check()
        except ValueError as exc:
            raise UserError(str(exc)) from None
        return options
    if options is not None:
        raise UserError(f"--model {model} {refusal} apply to {', '.join(sorted(models))}")
    return None


def comparable_config(cfg: TrainConfig) -> dict[str, Any]:
    return stage_comparable_config(cfg, also_ignore=_NOT_COMPARED)


class ExponentialDecay:
    """lr(s) = lr · (lr_final / lr)^(s / max_steps) for groups with ``lr_final``; others stay constant."""

    def __init__(self, optimizer: torch.optim.Optimizer, max_steps: int):
        self.optimizer = optimizer
        self.max_steps = max_steps
        self.base = [(g["lr"], g.get("lr_final")) for g in optimizer.param_groups]
        self.last_step = 0

    def set_step(self, step: int) -> None:
        t = min(max(step / self.max_steps, 0.0), 1.0)
        for group, (lr, lr_final) in zip(self.optimizer.param_groups, self.base):
            group["lr"] = lr if lr_final is None else math.exp((1 - t) * math.log(lr) + t * math.log(lr_final))
        self.last_step = step

    def state_dict(self) -> dict[str, Any]:
        return {"last_step": self.last_step, "max_steps": self.max_steps,
                "base": [[lr, lr_final] for lr, lr_final in self.base]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.max_steps = int(state["max_steps"])
        self.base = [(lr, lr_final) for lr, lr_final in state["base"]]
        self.set_step(int(state["last_step"]))


class ViewSampler:
    """Training views in shuffled passes (a fresh permutation whenever the pass is used up)."""

    def __init__(self, indices: list[int], seed: int):
        self.indices = torch.tensor(indices, dtype=torch.int64)
        self.generator = torch.Generator().manual_seed(seed)
        self.queue: list[int] = []

    def next(self) -> int:
        if not self.queue:
            self.queue = self.indices[torch.randperm(len(self.indices), generator=self.generator)].tolist()
        return self.queue.pop(0)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state(), "queue": torch.tensor(self.queue, dtype=torch.int64)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])
        self.queue = state["queue"].tolist()


def sh_degree_at(step: int, interval: int, max_degree: int) -> int:
    """0 for steps 1..interval, then one more band every ``interval`` steps, up to ``max_degree``."""
    return min(max_degree, (step - 1) // interval)


class _SigintFlag:
    """First Ctrl-C asks the loop to checkpoint and stop at the end of the step; a second one aborts. A rank
    of a distributed run treats SIGTERM (what torchrun sends its workers when it is stopped) the same way."""

    def __init__(self, world: World | None = None):
        self.raised = False
        self.previous: dict[int, Any] = {}
        # Under torchrun a Ctrl-C reaches each rank twice (from the terminal, then forwarded by the agent),
        # and the agent itself escalates to SIGKILL after its shutdown timeout: repeats are not an abort.
        self.distributed = world is not None and world.distributed
        self.signals = [signal.SIGINT] + ([signal.SIGTERM] if self.distributed else [])

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.raised and not self.distributed:
            raise KeyboardInterrupt
        self.raised = True

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


@dataclass
class _Session:
    """Everything the loop mutates, gathered so that checkpoints save and restore it in one place."""

    model: Any
    optimizer: torch.optim.Optimizer
    scheduler: ExponentialDecay
    strategy: DensityStrategy | None
    sampler: ViewSampler | RaySampler
    split_generator: torch.Generator
    # early stopping: best validation loss so far, its step, checks since it last improved
    early: dict[str, Any] = field(default_factory=lambda: {"best": None, "best_step": 0, "bad": 0})
    trained_s: float = 0.0  # training time of the steps before this process took over (resumed runs)
    checkpoint_batch: dict[str, Any] | None = None  # the ranks and batch of the run a resumed checkpoint ends

    def payload(self, config: dict[str, Any], distributed: dict[str, Any] | None = None) -> dict[str, Any]:
        return {
            "model_name": self.model.name,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "strategy_state": self.strategy.state_dict() if self.strategy else {},
            "rng_states": {**global_rng_states(), "sampler": self.sampler.state_dict(),
                           "densify": self.split_generator.get_state()},
            "early_stopping": dict(self.early),
            "trained_s": self.trained_s,
            "config": config,
            "distributed": dict(distributed or {"world_size": 1, "global_batch": 1}),
            "tool_version": __version__,
        }


def run(cfg: TrainConfig) -> Path:
    threads = torch.get_num_threads()
    quiet = console.quiet
    try:
        return _run(cfg)
    finally:  # --num-threads holds for this run only (the process may go on: `run`, tests, notebooks)
        torch.set_num_threads(threads)
        console.quiet = quiet


def _run(cfg: TrainConfig) -> Path:
    cfg = resolve(cfg)
    device = training_device(cfg.backend)  # before anything is written: a bad --backend leaves no trace
    world = init_world(device.type, cfg.dist_timeout)
    if device.type == "cuda":  # under NCCL each rank has its own GPU (LOCAL_RANK), set as current by init_world
        device = torch.device("cuda", torch.cuda.current_device())
    try:
        if world.distributed and not world.is_main:
            console.quiet = True  # rank 0 speaks for the run; the others print only their own failures
        return _run_ranks(cfg, device, world)
    finally:
        world.close()


def _run_ranks(cfg: TrainConfig, device: torch.device, world: World) -> Path:
    work = Path(cfg.work)
    calib, seed_dir = work / "calibrate", work / "seed"
    require_done(calib, "calibrate")
    require_done(seed_dir, "seed")
    init_ply = seed_dir / "gaussians_init.ply"
    run_dir = work / "train" / cfg.run_name
    inputs = hash_inputs({"gaussians_init": init_ply, "sparse": calib / "sparse"})
    config = comparable_config(cfg)

    # Every rank reads the run folder and takes the same decision; only rank 0 then changes it.
    previous = read_manifest(run_dir)
    if run_dir.exists() and previous is None and any(run_dir.iterdir()):
        raise UserError(f"exists but is not a scatter-recon train run (no {MANIFEST}); move it away or pick "
                        "another --run-name", run_dir)
    if previous is not None and isinstance(previous.get("config"), dict):
        # runs from before --batch-size took one view per step
        previous = {**previous, "config": {"batch_size": 1, **previous["config"]}}
    same = previous is not None and previous.get("inputs") == inputs and previous.get("config") == config
    clear = cfg.force
    if previous is not None and not cfg.force:
        if previous.get("status") == "done":
            if same:
                info(f"[green]train[/green]: up to date, skipped (inputs and config unchanged; --force re-runs) "
                     f"→ {run_dir}")
                return run_dir
            if cfg.resume:
                raise UserError(f"the finished run here has other inputs or config ({_diff(previous, inputs, config)}); "
                                "--force starts it over", run_dir)
            info("[yellow]train[/yellow]: inputs or config changed, re-running from scratch")
            clear = True
        elif not cfg.resume:
            raise UserError(f"an unfinished training run is here (status {previous.get('status')!r}); pass --resume "
                            "to continue it or --force to start over", run_dir)
        elif not same:
            raise UserError(f"cannot resume: inputs or config differ from the run here "
                            f"({_diff(previous, inputs, config)}); --force starts over", run_dir)

    ckpt_dir = run_dir / CKPT_DIR
    resume_from = latest_checkpoint(ckpt_dir) if cfg.resume and not clear else None
    if cfg.resume and resume_from is None and previous is not None and not clear:
        info("train: no checkpoint yet in the unfinished run, starting from step 0")
        clear = True
    # rank 0's checkpoint for all (a rank on another node must see the same work folder)
    resume_step = world.broadcast_int(int(resume_from.name[5:14]) if resume_from else -1, "start of the run")
    if resume_step >= 0 and not world.is_main:
        resume_from = ckpt_dir / checkpoint_name(resume_step)
        if not resume_from.is_file():
            raise UserError(f"rank {world.rank} cannot see rank 0's checkpoint: every node needs the same work "
                            "folder (a shared file system)", resume_from)
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    record = {
        "format_version": 1, "stage": "train", "status": "running", "tool_version": __version__,
        "started": started, "inputs": inputs, "config": config, "outputs": {},
    }
    if world.is_main:
        if clear:
            _clear(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic.write_json(run_dir / MANIFEST, record)
    world.barrier("the run folder")

    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    _seed_everything(cfg.seed)
    from .io.ply import read_gaussian_ply
    from .scene.dataset import load_dataset

    dataset = load_dataset(calib, downscale=cfg.downscale, image_cache_mb=cfg.image_cache_mb)
    train_idx, test_idx = dataset.split("train"), dataset.split("test")
    val_idx = validation_views(train_idx, cfg.val_views) if cfg.patience else []
    if val_idx and len(train_idx) <= len(val_idx):
        if world.is_main:
            _write_status(run_dir, record, "failed", error="too few views for validation")
        raise UserError(f"early stopping holds out {len(val_idx)} training views but there are only "
                        f"{len(train_idx)}; lower --val-views or pass --patience 0", calib)
    train_idx = [i for i in train_idx if i not in val_idx]
    images = DeviceImages(dataset.images, device, int(cfg.image_cache_mb * 2**20))
    cameras = [camera_from_view(v, device) for v in dataset.views]
    model = MODELS[cfg.model](read_gaussian_ply(init_ply), dataset, cfg).to(device)
    model.attach(dataset, train_idx)
    session = _new_session(cfg, model, dataset, train_idx)

    start_step = 0
    if resume_from is not None:
        start_step = _restore(session, cfg, resume_from, config)
        if world.is_main:
            _truncate_metrics(run_dir / METRICS, start_step)
        info(f"train: resumed from {resume_from.name} (step {start_step})")
    elif world.is_main:
        (run_dir / METRICS).unlink(missing_ok=True)
    # every rank starts from rank 0's numbers (as DDP does), whatever a rank's device made of the start
    broadcast_parameters(world, _parameters(session.optimizer))
    global_batch = cfg.batch_size * world.size
    distributed = {"world_size": world.size, "backend": world.backend or "none", "batch_size": cfg.batch_size,
                   "global_batch": global_batch}
    record["distributed"] = distributed
    before = session.checkpoint_batch
    if before and (before.get("world_size"), before.get("global_batch")) != (world.size, global_batch):
        info(f"train: the checkpoint's run had {before.get('world_size')} process(es) and "
             f"{before.get('global_batch')} view(s) per step; from step {start_step + 1} on it has {world.size} "
             f"and {global_batch}")

    val_text = f" / {len(val_idx)} validation (patience {cfg.patience})" if val_idx else ""
    batch_text = ""
    if global_batch > 1:
        batch_text = (f", {global_batch} views per step" + (f" ({world.size} ranks × {cfg.batch_size}, "
                      f"{world.backend})" if world.distributed else ""))
    info(f"train: {cfg.model} on {device.type}, {_size_text(model)}, {len(train_idx)} train / "
         f"{len(test_idx)} test{val_text} views ({dataset.views[0].width}×{dataset.views[0].height}){batch_text}, "
         f"steps {start_step + 1}..{cfg.max_steps}, seed {cfg.seed}")
    t0 = time.perf_counter()
    trained_before = session.trained_s
    last_ckpt = resume_from
    final_eval: dict[str, float] = {}
    stopped_by = "max_steps"
    warm_t = None
    # the clock for the expected time starts after the first step (which also builds kernels) and again
    # when density control ends, from where the number of Gaussians, and so the rate, stays put
    clock_from = {start_step + 1}
    if cfg.densify.enabled and start_step + 1 < cfg.densify.refine_stop < cfg.max_steps:
        clock_from.add(cfg.densify.refine_stop)
    kill_at = _test_kill_step(world)
    metrics_path = run_dir / METRICS if world.is_main else Path(os.devnull)
    with open(metrics_path, "a", encoding="utf-8") as metrics_file, _SigintFlag(world) as sigint, \
            progress() as bar:
        task = bar.add_task(f"train {cfg.run_name}", total=cfg.max_steps, completed=start_step, stats="")
        stopped_at = None
        for step in range(start_step + 1, cfg.max_steps + 1):
            if kill_at is not None and step == kill_at[0]:
                os.kill(os.getpid(), kill_at[1])
            loss_value, train_psnr, extra = _train_step(cfg, session, step, images, cameras, world)
            if not math.isfinite(loss_value) or not _finite_params(session.optimizer):
                what = "loss" if not math.isfinite(loss_value) else "parameters"
                good = f"last good checkpoint {last_ckpt}" if last_ckpt else "no checkpoint was written yet"
                if world.is_main:
                    _write_status(run_dir, record, "failed", error=f"non-finite {what} at step {step}")
                raise UserError(f"training diverged: non-finite {what} at step {step}; {good} "
                                "(lower the learning rates, then --resume or --force)", run_dir)
            validate_now = bool(val_idx) and step % cfg.val_every == 0
            if validate_now:
                value = validation_loss(session.model, cameras, images, val_idx, cfg, step) if world.is_main else 0.0
                extra["val_loss"] = _from_rank0(world, value, "the validation loss")
                if _early_stop_update(session.early, extra["val_loss"], step, cfg):
                    stopped_at, stopped_by = step, "early_stopping"
            session.trained_s = trained_before + time.perf_counter() - t0
            out_of_time = (cfg.max_minutes is not None and stopped_at is None and step < cfg.max_steps
                           and session.trained_s >= 60 * cfg.max_minutes)
            # the ranks agree on stopping: rank 0's clock, and a Ctrl-C / SIGTERM that any rank has seen
            out_of_time, interrupted = _agree(world, out_of_time, sigint.raised)
            if out_of_time:
                stopped_at, stopped_by = step, "max_minutes"
            if step in clock_from:
                warm_t = time.perf_counter()
            elif step - FORECAST_STEPS in clock_from and cfg.max_steps - step >= FORECAST_MIN_LEFT:
                _forecast(cfg, step, FORECAST_STEPS / max(time.perf_counter() - warm_t, 1e-9),
                          _size_text(session.model))
            last = step == cfg.max_steps or stopped_at is not None
            evaluate_now = cfg.eval_every and step % cfg.eval_every == 0 and not last
            if world.is_main and (step % cfg.log_every == 0 or evaluate_now or validate_now or last):
                row = {"step": step, "loss": loss_value, "train_psnr": train_psnr,
                       "num_gaussians": session.model.num_gaussians,
                       "sh_degree": sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree),
                       "lr_means": session.optimizer.param_groups[0]["lr"], **extra,
                       **session.model.log_values()}
                if evaluate_now or last:
                    final_eval = evaluate(session.model, cameras, images, test_idx, cfg, step)
                    row.update(final_eval)
                row["elapsed_s"] = round(time.perf_counter() - t0, 3)
                metrics_file.write(json.dumps(row) + "\n")
                metrics_file.flush()
                bar.update(task, stats=_stats_text(row))
            if step % cfg.checkpoint_every == 0 or last or interrupted:
                if world.is_main:
                    last_ckpt = save_checkpoint(ckpt_dir, step, session.payload(config, distributed))
                    prune_checkpoints(ckpt_dir, cfg.keep_checkpoints)
                else:
                    last_ckpt = ckpt_dir / checkpoint_name(step)
            bar.update(task, completed=step)
            if stopped_by == "early_stopping":
                info(f"train: early stop at step {step}: validation loss has not improved for {cfg.patience} "
                     f"checks (best {session.early['best']:.5f} at step {session.early['best_step']})")
                break
            if stopped_by == "max_minutes":
                info(f"train: time budget of {cfg.max_minutes:g} min reached at step {step} of {cfg.max_steps}")
                break
            if interrupted and step != cfg.max_steps:
                if world.is_main:
                    _write_status(run_dir, record, "interrupted", step=step)
                raise TrainingInterrupted(f"interrupted at step {step}; checkpoint written to {last_ckpt} "
                                          "(continue with --resume)")

    _test_dump_rank_state(world, session)
    if not world.is_main:
        world.barrier("the end of the run")  # leave together: rank 0 is writing the run's files
        return run_dir
    from .io.ply import write_gaussian_ply

    ply = session.model.to_ply()
    if ply is not None:
        write_gaussian_ply(run_dir / POINT_CLOUD, ply)
    artifacts = session.model.artifacts()
    for file_name, content in artifacts.items():
        atomic.write_json(run_dir / file_name, content)
    record.update({
        "status": "done", "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "wall_s": round(time.perf_counter() - t0, 3),
        "outputs": {**({"point_cloud": POINT_CLOUD} if ply is not None else {}), "metrics": METRICS, **{Path(n).stem: n for n in artifacts},
                    "checkpoint": str(last_ckpt.relative_to(run_dir)) if last_ckpt else None},
        "result": {"steps": stopped_at or cfg.max_steps, "stopped_by": stopped_by,
                   "train_s": round(session.trained_s, 3), "num_gaussians": session.model.num_gaussians,
                   **final_eval},
    })
    if val_idx:
        record["result"]["early_stopping"] = {
            "stopped_at": stopped_at, "best_val_loss": session.early["best"],
            "best_step": session.early["best_step"], "validation_views": [dataset.names[i] for i in val_idx]}
    atomic.write_json(run_dir / MANIFEST, record)
    world.barrier("the end of the run")
    psnr_text = f", test PSNR {final_eval['test_psnr']:.2f} dB" if final_eval.get("test_psnr") is not None else ""
    info(f"train: done, {_size_text(session.model)}{psnr_text} → {run_dir}")
    return run_dir


FORECAST_STEPS = 10  # steps timed (after the first) for the expected training time
FORECAST_MIN_LEFT = 100  # ... printed when at least this many steps are left


def _forecast(cfg: TrainConfig, step: int, rate: float, size: str) -> None:
    """One line with the expected training time at the rate of the last few steps."""
    remaining = cfg.max_steps - step
    minutes = remaining / rate / 60
    text = f"train: {rate:.1f} it/s with {size}: about {minutes:.1f} min for the {remaining} steps left"
    if cfg.densify.enabled and step < cfg.densify.refine_stop:
        cap = f", at most {cfg.densify.max_gaussians}" if cfg.densify.max_gaussians else ""
        text = (f"train: {rate:.1f} it/s with {size}: at least {minutes:.1f} min for the {remaining} "
                f"steps left, more as density control adds Gaussians until step {cfg.densify.refine_stop}{cap} "
                "(a second estimate follows then)")
    if cfg.max_minutes is not None:
        text += f"; stops after {cfg.max_minutes:g} min of training"
    info(text)


def _new_session(cfg: TrainConfig, model, dataset, train_idx: list[int]) -> _Session:
    optimizer = torch.optim.Adam(model.param_groups(), lr=0.0, eps=1e-15)
    scheduler = ExponentialDecay(optimizer, cfg.max_steps)
    strategy = None
    if getattr(model, "gaussians", None) is not None and cfg.densify.enabled:
        strategy = DensityStrategy(cfg.densify, scene_extent(dataset), model.num_gaussians,
                                   device=model.gaussians["means"].device)
    if model.rays_per_step:
        sizes = [(int(dataset.views[i].width), int(dataset.views[i].height)) for i in train_idx]
        sampler = RaySampler(train_idx, sizes, model.rays_per_step, cfg.seed)
    else:
        sampler = ViewSampler(train_idx, cfg.seed)
    return _Session(model=model, optimizer=optimizer, scheduler=scheduler, strategy=strategy, sampler=sampler,
                    split_generator=torch.Generator().manual_seed(cfg.seed + 1))


def _restore(session: _Session, cfg: TrainConfig, path: Path, config: dict[str, Any]) -> int:
    data = load_checkpoint(path)
    if isinstance(data.get("config"), dict) and "batch_size" not in data["config"]:
        data["config"] = {"batch_size": 1, **data["config"]}  # written before --batch-size (one view per step)
    if data.get("config") != config:
        raise UserError("checkpoint was written with another config; --force starts over", path)
    if data.get("model_name") != session.model.name:
        raise UserError(f"checkpoint holds model {data.get('model_name')!r}, not {session.model.name!r}", path)
    session.model.load_state_dict(data["model"])
    # parameters were replaced, so the optimiser is rebuilt on them before its state is loaded
    session.optimizer = torch.optim.Adam(session.model.param_groups(), lr=0.0, eps=1e-15)
    session.optimizer.load_state_dict(data["optimizer"])
    session.scheduler = ExponentialDecay(session.optimizer, cfg.max_steps)
    session.scheduler.load_state_dict(data["scheduler"])
    if session.strategy is not None:
        session.strategy.load_state_dict(data["strategy_state"])
    rng = data["rng_states"]
    set_global_rng_states(rng)
    session.sampler.load_state_dict(rng["sampler"])
    session.split_generator.set_state(rng["densify"])
    session.early = dict(data.get("early_stopping", session.early))
    session.trained_s = float(data.get("trained_s", 0.0))
    session.checkpoint_batch = data.get("distributed")
    return int(data["step"])


def _train_step(cfg: TrainConfig, s: _Session, step: int, images, cameras,
                world: World | None = None) -> tuple[float, float, dict[str, float]]:
    """One optimiser update over the step's views; returns (loss, train PSNR, the logged loss terms and
    render statistics), each the mean over the step's views on all ranks.

    The step draws ``batch_size × ranks`` views; rank r renders its ``batch_size`` of them, one at a time,
    each adding the gradient of its loss / (views in the step) (gradient accumulation: one render's graph
    in memory at a time). The gradients and the density statistics are then summed over the ranks, so every
    rank takes the same Adam step and the same densify / prune decisions."""
    from .losses import photometric_loss
    from .metrics import mse, psnr

    world = world or World()
    s.scheduler.set_step(step)
    if s.model.rays_per_step:
        # a batch of rays across the training views; the loss is NeRF's squared error (SSIM needs whole images)
        view_ids, pixels = s.sampler.next()
        target = _pixels_of(images, view_ids, pixels)
        render = s.model.train_rays(view_ids, pixels)
        loss = mse(render.rgb, target)
        terms = {name: (1.0, mse(pred, target)) for name, pred in render.aux.items()}
        extra: dict[str, float] = {}
        loss = _with_terms(cfg, step, loss, terms, extra)
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            return loss_value, float("nan"), extra
        loss.backward()
        s.optimizer.step()
        s.optimizer.zero_grad(set_to_none=True)
        return loss_value, psnr(render.rgb.detach().clamp(0, 1), target), extra

    total = cfg.batch_size * world.size
    batch = [s.sampler.next() for _ in range(total)]  # the same draw on every rank
    first = world.rank * cfg.batch_size
    sh_degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    stats = s.strategy is not None and s.strategy.cfg.collects_stats(step)
    if total > 1:
        before = [b.clone() for b in s.model.shared_buffers()] if world.distributed else []
        s.model.begin_batch(total)
    loss_sum = psnr_sum = 0.0
    failed = 0
    sums: dict[str, float] = {}
    view_stats = []
    for slot in range(first, first + cfg.batch_size):
        index = batch[slot]
        if total > 1:
            s.model.begin_view(slot)
        camera, target = cameras[index], images[index]
        render = s.model.render(camera, sh_degree=sh_degree, backend=cfg.backend)
        if s.strategy is not None:
            s.strategy.step_pre_backward(render.means2d)
        loss, _, _ = photometric_loss(render.rgb, target)
        extra = {}
        if render.transmission is not None:
            extra["mean_transmission"] = float(render.transmission.detach().mean())
        loss = _with_terms(cfg, step, loss, s.model.regularizers(render, index), extra)
        value = float(loss.detach())
        for key, v in extra.items():
            sums[key] = sums.get(key, 0.0) + v
        if not math.isfinite(value):
            failed += 1
            continue
        loss_sum += value
        (loss / total if total > 1 else loss).backward()
        if stats:
            view_stats.append(s.strategy.view_statistics(render.means2d, render.radii, camera.width, camera.height,
                                                         grad_scale=float(total)))
        psnr_sum += psnr(render.rgb.detach().clamp(0, 1), target)
    if total > 1:
        s.model.end_batch()
        if before:
            _merge_buffers(world, before, s.model.shared_buffers(), step)
    if world.distributed:
        keys = list(sums)  # the same terms in the same order on every rank
        summary = torch.tensor([loss_sum, psnr_sum, float(failed), *(sums[k] for k in keys)], dtype=torch.float64,
                               device=world.device)
        world.all_reduce_(summary, what=f"the loss of step {step}")
        loss_sum, psnr_sum, failed = float(summary[0]), float(summary[1]), int(summary[2])
        sums = dict(zip(keys, summary[3:].tolist()))
    extra = {k: v / total for k, v in sums.items()}  # x / 1 is x exactly: one-view steps are unchanged
    if failed:
        s.optimizer.zero_grad(set_to_none=True)
        return float("nan"), float("nan"), extra
    all_reduce_gradients(world, _parameters(s.optimizer))
    if stats:
        grad2d, count, radius = view_stats[0]
        for g, c, r in view_stats[1:]:
            grad2d, count, radius = grad2d + g, count + c, torch.maximum(radius, r)
        if world.distributed:
            n = grad2d.shape[0]
            summed = world.all_reduce_(torch.cat([grad2d, count]).to(world.device),
                                       what=f"the density statistics of step {step}").to(grad2d.device)
            grad2d, count = summed[:n], summed[n:]
            radius = world.all_reduce_(radius.to(world.device), "max",
                                       what=f"the density statistics of step {step}").to(grad2d.device)
        s.strategy.add_statistics(grad2d, count, radius)
    s.optimizer.step()
    s.optimizer.zero_grad(set_to_none=True)
    if s.strategy is not None:
        done = s.strategy.step_post_optimizer(step, s.model.gaussians, s.optimizer, s.split_generator)
        if done and world.distributed:
            _check_ranks_agree(world, s, step)
        if s.model.num_gaussians == 0:
            raise UserError(f"density control pruned every Gaussian at step {step} ({done}); "
                            "raise --prune-opacity or use --no-densify")
    return loss_sum / total, psnr_sum / total, extra


def _with_terms(cfg: TrainConfig, step: int, loss: torch.Tensor, terms: dict[str, tuple[float, torch.Tensor]],
                extra: dict[str, float]) -> torch.Tensor:
    """The photometric ``loss`` plus weight × value of each of the model's ``terms``, logging each value
    unweighted in ``extra`` (the weights are in the manifest); NaN at ``cfg.fail_at_step`` (a test hook)."""
    if terms:
        extra["loss_photo"] = float(loss.detach())
    for name, (weight, value) in terms.items():
        loss = loss + weight * value
        extra[f"loss_{name}"] = float(value.detach())
    if cfg.fail_at_step is not None and step == cfg.fail_at_step:
        loss = loss * float("nan")
    return loss


def _parameters(optimizer: torch.optim.Optimizer) -> list[torch.Tensor]:
    return [p for group in optimizer.param_groups for p in group["params"]]


@torch.no_grad()
def _check_ranks_agree(world: World, s: _Session, step: int) -> None:
    """After density control: every rank holds the same number of Gaussians and the same parameters (their
    sum, compared as min = max over the ranks); anything else would be a bug that silently forks the run."""
    params = _parameters(s.optimizer)
    probe = torch.tensor([float(s.model.num_gaussians), *(float(p.double().sum()) for p in params)],
                         dtype=torch.float64, device=world.device)
    low = world.all_reduce_(probe.clone(), "min", what=f"the rank check of step {step}")
    high = world.all_reduce_(probe.clone(), "max", what=f"the rank check of step {step}")
    if not torch.equal(low, high):
        raise RuntimeError(f"ranks hold different models after density control at step {step} "
                           f"({int(low[0])}..{int(high[0])} Gaussians)")


@torch.no_grad()
def _merge_buffers(world: World, before: list[torch.Tensor], after: list[torch.Tensor], step: int) -> None:
    """Every rank's copy of the model's caches gets the entries any rank changed this step (the ranks render
    different views, which write different entries; an entry two ranks wrote gets their mean)."""
    for old, new in zip(before, after):
        changed = new != old
        value = torch.where(changed, new, torch.zeros_like(new)).to(torch.float64)
        packed = torch.stack([value, changed.to(torch.float64)]).to(world.device)
        world.all_reduce_(packed, what=f"the model caches of step {step}")
        writers = packed[1].to(new.device)
        merged = torch.where(writers > 0, (packed[0].to(new.device) / writers.clamp_min(1)).to(new.dtype), new)
        new.copy_(merged)


def _agree(world: World, out_of_time: bool, interrupted: bool) -> tuple[bool, bool]:
    """(rank 0's out-of-time decision, whether any rank was interrupted), the same on every rank."""
    if not world.distributed:
        return out_of_time, interrupted
    flags = torch.tensor([float(out_of_time and world.is_main), float(interrupted)], device=world.device)
    world.all_reduce_(flags, "max", what="the end of the step")
    return bool(flags[0] > 0), bool(flags[1] > 0)


def _from_rank0(world: World, value: float, what: str) -> float:
    if not world.distributed:
        return value
    return float(world.broadcast_(torch.tensor([value], dtype=torch.float64, device=world.device), what)[0])


class DeviceImages:
    """The dataset's photos as float32 tensors on the training device, read when a step needs them (the
    dataset's LazyImages decides what stays in memory on the host). On CUDA the 8-bit pixels of the photos used
    so far also stay on the GPU, least recently used first out, within ``cache_bytes``: a step then uploads
    nothing, and the conversion to float happens there (the same numbers: one correctly rounded division)."""

    def __init__(self, images, device: torch.device, cache_bytes: int = 0, keep_on_device: bool | None = None):
        self.images, self.device = images, device
        keep = device.type == "cuda" if keep_on_device is None else keep_on_device
        self.cache_bytes = int(cache_bytes) if keep else 0
        self._held = 0
        self._on_device: dict[int, torch.Tensor] = {}  # insertion order = least recently used first

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> torch.Tensor:
        if not self.cache_bytes:
            return torch.from_numpy(np.ascontiguousarray(self.images[i])).to(self.device)
        pixels = self._on_device.pop(i, None)
        if pixels is None:
            pixels = torch.from_numpy(np.ascontiguousarray(self.images.raw(i))).to(self.device)
            self._held += pixels.nbytes
            while self._held > self.cache_bytes and self._on_device:
                self._held -= self._on_device.pop(next(iter(self._on_device))).nbytes
        if pixels.nbytes <= self.cache_bytes:
            self._on_device[i] = pixels
        else:
            self._held -= pixels.nbytes
        return pixels.float() / 255.0

    def pixels(self, i: int, xy: torch.Tensor) -> torch.Tensor:
        """Photo ``i``'s colours [P, 3] at integer pixels ``xy`` [P, 2] (x, y), on the device."""
        xy = xy.cpu().numpy()
        return torch.from_numpy(self.images.pixels(i, xy[:, 1], xy[:, 0])).to(self.device)


# ---- test hooks (environment variables, read only by the tests) ----
def _test_kill_step(world: World) -> tuple[int, int] | None:
    """SCATTER_RECON_TEST_KILL="RANK:STEP[:stop]": at the start of that step that rank SIGKILLs itself (or,
    with ``stop``, SIGSTOPs itself: a rank that hangs). Returns (step, signal) for this rank."""
    spec = os.environ.get("SCATTER_RECON_TEST_KILL")
    if not spec:
        return None
    rank, step, *how = spec.split(":")
    sig = signal.SIGSTOP if how == ["stop"] else signal.SIGKILL
    return (int(step), sig) if int(rank) == world.rank else None


def _test_dump_rank_state(world: World, s: _Session) -> None:
    """SCATTER_RECON_TEST_RANK_STATE=DIR: each rank writes its final model to DIR/rank-R.pt."""
    folder = os.environ.get("SCATTER_RECON_TEST_RANK_STATE")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        torch.save(s.model.state_dict(), Path(folder) / f"rank-{world.rank}.pt")


def _pixels_of(images: DeviceImages, views: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """The photos' colours [B, 3] at integer ``pixels`` [B, 2] (x, y) of ``views`` [B]."""
    out = torch.empty(views.shape[0], 3, dtype=torch.float32, device=images.device)
    for v in views.unique().tolist():
        rows = (views == v).nonzero()[:, 0]
        out[rows.to(out.device)] = images.pixels(v, pixels[rows])
    return out


@torch.no_grad()
def evaluate(model, cameras, images, indices: list[int], cfg: TrainConfig, step: int) -> dict[str, float]:
    """Mean PSNR and SSIM over the held-out views at ``step``'s SH degree (renders clamped to [0, 1])."""
    from .losses import ssim
    from .metrics import psnr

    if not indices:
        return {"test_psnr": None, "test_ssim": None}
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    psnrs, ssims = [], []
    for i in indices:
        rgb = model.render(cameras[i], sh_degree=degree, backend=cfg.backend).rgb.clamp(0, 1)
        psnrs.append(psnr(rgb, images[i]))
        if min(rgb.shape[:2]) >= 11:  # SSIM needs a whole 11×11 window
            ssims.append(float(ssim(rgb, images[i])))
    return {"test_psnr": float(np.mean(psnrs)), "test_ssim": float(np.mean(ssims)) if ssims else None}


def validation_views(train_idx: list[int], count: int) -> list[int]:
    """``count`` training views spread evenly over the (name-sorted) training split, held out for validation."""
    n = len(train_idx)
    if count <= 0 or n == 0:
        return []
    picks = sorted({min(n - 1, int((k + 0.5) * n / count)) for k in range(count)})
    return [train_idx[p] for p in picks]


@torch.no_grad()
def validation_loss(model, cameras, images, indices: list[int], cfg: TrainConfig, step: int) -> float:
    """Mean photometric loss (the training loss without the model's extra terms) over ``indices``."""
    from .losses import photometric_loss

    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    losses = [float(photometric_loss(model.render(cameras[i], sh_degree=degree, backend=cfg.backend).rgb,
                                     images[i])[0]) for i in indices]
    return float(np.mean(losses))


def _early_stop_update(state: dict[str, Any], value: float, step: int, cfg: TrainConfig) -> bool:
    """Record a validation loss; True when training should stop. Checks during density control (whose
    opacity resets raise the loss on purpose) update the best value but never count against patience."""
    densifying = cfg.densify.enabled and step < cfg.densify.refine_stop
    if state["best"] is None or value < state["best"] * (1 - 1e-4):
        state.update(best=value, best_step=step, bad=0)
        return False
    if densifying:
        return False
    state["bad"] += 1
    return state["bad"] >= cfg.patience


def training_device(backend: str) -> torch.device:
    """CUDA for --backend cuda (an error without it) and for auto when CUDA and gsplat are there."""
    from .raster.api import _gsplat_available

    cuda_ready = torch.cuda.is_available() and _gsplat_available()
    if backend == "cuda" and not cuda_ready:
        what = "no CUDA device is visible" if not torch.cuda.is_available() else "gsplat is not installed"
        raise UserError(f"--backend cuda: {what} (pip install -c constraints.txt -e '.[cuda]' on a CUDA machine)")
    return torch.device("cuda" if backend == "cuda" or (backend == "auto" and cuda_ready) else "cpu")


def _finite_params(optimizer: torch.optim.Optimizer) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in _parameters(optimizer))


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _clear(run_dir: Path) -> None:
    if run_dir.exists():
        shutil.rmtree(run_dir)


def _diff(previous: dict, inputs: dict, config: dict) -> str:
    parts = [f"input {k}" for k in sorted(set(inputs) | set(previous.get("inputs", {})))
             if inputs.get(k) != previous.get("inputs", {}).get(k)]
    old = previous.get("config", {})
    for key in sorted(set(config) | set(old)):
        if config.get(key) != old.get(key):
            parts.append(f"{key}: {json.dumps(old.get(key))} → {json.dumps(config.get(key))}")
    return "; ".join(parts) or "nothing"


def _write_status(run_dir: Path, record: dict, status: str, **extra) -> None:
    atomic.write_json(run_dir / MANIFEST, {**record, "status": status, **extra})


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop rows logged after ``step`` (they will be logged again by the resumed run)."""
    if not path.exists():
        return
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                rows.append(line)
        except json.JSONDecodeError:
            break  # a line cut short by a kill: everything after it is gone too
    atomic.write_text(path, "".join(r + "\n" for r in rows))


def _size_text(model) -> str:
    """"N Gaussians", or the parameter count of a model without Gaussians."""
    if getattr(model, "gaussians", None) is not None:
        return f"{model.num_gaussians} Gaussians"
    return f"{model.num_parameters} network parameters, {model.rays_per_step} rays per step"


def _stats_text(row: dict[str, Any]) -> str:
    text = f"loss {row['loss']:.4f}  PSNR {row['train_psnr']:.2f}  N {row['num_gaussians']}"
    if row.get("test_psnr") is not None:
        text += f"  test {row['test_psnr']:.2f} dB"
    return text



def config_from_record(record: dict[str, Any], work: Path) -> TrainConfig:
    """The TrainConfig of a run in ``work`` from its manifest's ``config`` (JSON types, nested dataclasses)."""
    from dataclasses import fields

    from .model.strategy import DensifyConfig

    raw = dict(record)
    names = {f.name for f in fields(TrainConfig)}
    kwargs = {k: v for k, v in raw.items() if k in names}
    kwargs["work"] = Path(work)
    if kwargs.get("densify") is not None:
        kwargs["densify"] = DensifyConfig(**kwargs["densify"])
    if kwargs.get("learning_rates") is not None:
        kwargs["learning_rates"] = GaussianLearningRates(**kwargs["learning_rates"])
    if kwargs.get("medium") is not None:
        kwargs["medium"] = MediumConfig(**kwargs["medium"])
    if kwargs.get("consistency") is not None:
        kwargs["consistency"] = ConsistencyConfig(**kwargs["consistency"])
    if kwargs.get("nerf") is not None:
        kwargs["nerf"] = NerfConfig(**kwargs["nerf"])
    if kwargs.get("background") is not None:
        kwargs["background"] = tuple(kwargs["background"])
    return TrainConfig(**kwargs)


def load_run(run_dir: Path, device: torch.device | str = "cpu", *, load_images: bool = True):
    """(model, dataset, cfg, step) of a finished or checkpointed run, from its newest checkpoint
    (``load_images=False``: the dataset without its photos, for rendering only)."""
    from dataclasses import replace as dc_replace

    from .io.ply import read_gaussian_ply
    from .scene.dataset import load_dataset

    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    if manifest is None:
        raise UserError(f"not a train run (no {MANIFEST})", run_dir)
    ckpt = latest_checkpoint(run_dir / CKPT_DIR)
    if ckpt is None:
        raise UserError("the run has no checkpoint yet", run_dir)
    cfg = config_from_record(manifest["config"], run_dir.parent.parent)  # WORK/train/<run>
    work = Path(cfg.work)
    dataset = load_dataset(work / "calibrate", downscale=cfg.downscale, load_images=load_images)
    build_cfg = cfg
    if cfg.medium is not None:  # the checkpoint replaces the starting medium: skip the haze-lines pass
        build_cfg = dc_replace(cfg, medium=dc_replace(cfg.medium, init="default"))
    model = MODELS[cfg.model](read_gaussian_ply(work / "seed" / "gaussians_init.ply"), dataset, build_cfg)
    data = load_checkpoint(ckpt)
    model.to(device)
    model.load_state_dict(data["model"])
    return model, dataset, cfg, int(data["step"])
