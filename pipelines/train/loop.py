"""The training loop every model shares; it knows no model by name (the model interface is `model.base`).

One step: pick a training view (a shuffled pass over the train split, as 3DGS), render it, loss
0.8·L1 + 0.2·(1 − SSIM) of ``model.photo(render, view)`` (the render, or the render through the view's
appearance) against the photo, plus the model's own terms (``model.regularizers(render, view)`` gives each as
weight and value: the loss adds weight × value, metrics.jsonl logs the value), backward, density
statistics, Adam step, then refine / opacity reset when the schedule says so. The SH degree starts at 0
and rises by one every ``sh_degree_interval`` steps. A model learns its training views through
``model.attach`` and adds its logged values (``model.log_values``) and files (``model.artifacts``, e.g.
``medium.json``) through the interface. A model that trains on rays (``rays_per_step`` > 0) gets a batch
of rays across the training views instead, with NeRF's squared error.

Batches and ranks: a step draws ``batch_size`` × ranks views from the sampler (the same draw on every rank);
each rank renders its ``batch_size`` of them one at a time, adding the gradient of loss / (views in the
step). The gradients, the density statistics and the model's per-view caches are then summed (merged) over
the ranks (`train.distributed`), so that every rank takes the same step and holds the same parameters.
Rank 0 alone writes.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..common import atomic
from ..common.checkpoint import checkpoint_name, latest_checkpoint, prune_checkpoints, save_checkpoint
from ..common.console import console, info, progress
from ..common.distributed import World, all_reduce_gradients, broadcast_parameters, init_world
from ..common.errors import UserError
from ..common.stage import MANIFEST, hash_inputs, plan_in_place, read_manifest, require_done
from ..losses import photometric_loss
from ..metrics import mse, psnr
from ..scene.views import DeviceImages, camera_from_view
from . import distributed as ranks
from .config import TrainConfig, comparable_config, model_spec, resolve, sh_degree_at, training_device, upgrade_record
from .progress import Clock, size_text, stats_text
from .runs import CKPT_DIR, METRICS, POINT_CLOUD, truncate_metrics
from .session import Session, SigintFlag, new_session, parameters, restore
from .validation import early_stop_update, evaluate, loss_space, validation_loss, validation_views


class TrainingInterrupted(UserError):
    """Ctrl-C: a checkpoint was written; exit status 130 like any interrupted command."""

    exit_code = 130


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


@dataclass
class _Run:
    """The run folder as this process opened it."""

    dir: Path
    record: dict[str, Any]  # the manifest being written (status, inputs, config, ...)
    config: dict[str, Any]  # the comparable config (also in every checkpoint)
    resume_from: Path | None  # the checkpoint to continue from


@dataclass
class _Data:
    dataset: Any
    train_idx: list[int]
    test_idx: list[int]
    val_idx: list[int]
    images: DeviceImages
    cameras: list


def _run_ranks(cfg: TrainConfig, device: torch.device, world: World) -> Path:
    opened = _open(cfg, world)
    if isinstance(opened, Path):  # up to date: skipped
        return opened
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    _seed_everything(cfg.seed)
    data = _load(cfg, device, world, opened)
    model = model_spec(cfg.model).build(_seed_gaussians(cfg), data.dataset, cfg).to(device)
    model.attach(data.dataset, data.train_idx)
    session = new_session(cfg, model, data.dataset, data.train_idx)
    start_step = 0
    if opened.resume_from is not None:
        start_step = restore(session, cfg, opened.resume_from, opened.config)
        if world.is_main:
            truncate_metrics(opened.dir / METRICS, start_step)
        info(f"train: resumed from {opened.resume_from.name} (step {start_step})")
    elif world.is_main:
        (opened.dir / METRICS).unlink(missing_ok=True)
    # every rank starts from rank 0's numbers (as DDP does), whatever a rank's device made of the start
    broadcast_parameters(world, parameters(session.optimizer))
    _announce(cfg, world, opened, data, session, device, start_step)
    t0 = time.perf_counter()
    result = _train(cfg, world, opened, data, session, start_step, t0)
    ranks.hook_dump_rank_state(world, session)
    if not world.is_main:
        world.barrier("the end of the run")  # leave together: rank 0 is writing the run's files
        return opened.dir
    return _finish(cfg, world, opened, data, session, result, t0)


def _open(cfg: TrainConfig, world: World) -> _Run | Path:
    """Decide what to do with WORK/train/<run> (every rank reads it and takes the same decision; rank 0 alone
    then changes it): the run folder when it is up to date, else the run to train."""
    work = Path(cfg.work)
    calib, seed_dir = work / "calibrate", work / "seed"
    require_done(calib, "calibrate")
    require_done(seed_dir, "seed")
    run_dir = work / "train" / cfg.run_name
    inputs = hash_inputs({"gaussians_init": seed_dir / "gaussians_init.ply", "sparse": calib / "sparse"})
    config = comparable_config(cfg)
    previous = read_manifest(run_dir)
    if previous is not None and isinstance(previous.get("config"), dict):
        previous = {**previous, "config": upgrade_record(previous["config"])}  # records of earlier versions
    plan = plan_in_place(run_dir, "train", previous, inputs, config, force=cfg.force, resume=cfg.resume,
                         what="train run", elsewhere="pick another --run-name")
    if plan.skip:
        return run_dir
    clear = plan.clear
    ckpt_dir = run_dir / CKPT_DIR
    resume_from = latest_checkpoint(ckpt_dir) if plan.resume else None
    if plan.resume and resume_from is None and previous is not None:
        info("train: no checkpoint yet in the unfinished run, starting from step 0")
        clear = True
    # rank 0's checkpoint for all (a rank on another node must see the same work folder)
    resume_step = world.broadcast_int(int(resume_from.name[5:14]) if resume_from else -1, "start of the run")
    if resume_step >= 0 and not world.is_main:
        resume_from = ckpt_dir / checkpoint_name(resume_step)
        if not resume_from.is_file():
            raise UserError(f"rank {world.rank} cannot see rank 0's checkpoint: every node needs the same work "
                            "folder (a shared file system)", resume_from)
    record = {
        "format_version": 1, "stage": "train", "status": "running", "tool_version": __version__,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "inputs": inputs, "config": config, "outputs": {},
    }
    if world.is_main:
        if clear and run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic.write_json(run_dir / MANIFEST, record)
    world.barrier("the run folder")
    return _Run(dir=run_dir, record=record, config=config, resume_from=resume_from)


def _load(cfg: TrainConfig, device: torch.device, world: World, opened: _Run) -> _Data:
    """The calibrated views and photos, split into train / test / validation, on the training device."""
    from ..scene.dataset import load_dataset

    calib = Path(cfg.work) / "calibrate"
    dataset = load_dataset(calib, downscale=cfg.downscale, image_cache_mb=cfg.image_cache_mb)
    train_idx, test_idx = dataset.split("train"), dataset.split("test")
    val_idx = validation_views(train_idx, cfg.val_views) if cfg.patience else []
    if val_idx and len(train_idx) <= len(val_idx):
        if world.is_main:
            _write_status(opened, "failed", error="too few views for validation")
        raise UserError(f"early stopping holds out {len(val_idx)} training views but there are only "
                        f"{len(train_idx)}; lower --val-views or pass --patience 0", calib)
    train_idx = [i for i in train_idx if i not in val_idx]
    images = DeviceImages(dataset.images, device, int(cfg.image_cache_mb * 2**20))
    cameras = [camera_from_view(v, device) for v in dataset.views]
    return _Data(dataset, train_idx, test_idx, val_idx, images, cameras)


def _seed_gaussians(cfg: TrainConfig):
    from ..io.ply import read_gaussian_ply

    return read_gaussian_ply(Path(cfg.work) / "seed" / "gaussians_init.ply")


def _announce(cfg: TrainConfig, world: World, opened: _Run, data: _Data, session: Session, device: torch.device,
              start_step: int) -> None:
    global_batch = cfg.batch_size * world.size
    opened.record["distributed"] = {"world_size": world.size, "backend": world.backend or "none",
                                    "batch_size": cfg.batch_size, "global_batch": global_batch}
    before = session.checkpoint_batch
    if before and (before.get("world_size"), before.get("global_batch")) != (world.size, global_batch):
        info(f"train: the checkpoint's run had {before.get('world_size')} process(es) and "
             f"{before.get('global_batch')} view(s) per step; from step {start_step + 1} on it has {world.size} "
             f"and {global_batch}")
    val_text = f" / {len(data.val_idx)} validation (patience {cfg.patience})" if data.val_idx else ""
    batch_text = ""
    if global_batch > 1:
        batch_text = (f", {global_batch} views per step" + (f" ({world.size} ranks × {cfg.batch_size}, "
                      f"{world.backend})" if world.distributed else ""))
    view = data.dataset.views[0]
    info(f"train: {cfg.model} on {device.type}, {size_text(session.model)}, {len(data.train_idx)} train / "
         f"{len(data.test_idx)} test{val_text} views ({view.width}×{view.height}){batch_text}, "
         f"steps {start_step + 1}..{cfg.max_steps}, seed {cfg.seed}")


@dataclass
class _Result:
    stopped_at: int | None = None
    stopped_by: str = "max_steps"
    final_eval: dict[str, Any] | None = None
    last_ckpt: Path | None = None


def _train(cfg: TrainConfig, world: World, opened: _Run, data: _Data, session: Session, start_step: int,
           t0: float) -> _Result:
    """Steps ``start_step + 1 .. max_steps``, or until early stopping, the time budget or Ctrl-C."""
    result = _Result(final_eval={}, last_ckpt=opened.resume_from)
    trained_before = session.trained_s
    clock = Clock(cfg, start_step)
    kill_at = ranks.hook_kill_step(world)
    ckpt_dir = opened.dir / CKPT_DIR
    metrics_path = opened.dir / METRICS if world.is_main else Path(os.devnull)
    with open(metrics_path, "a", encoding="utf-8") as metrics_file, SigintFlag(world) as sigint, progress() as bar:
        task = bar.add_task(f"train {cfg.run_name}", total=cfg.max_steps, completed=start_step, stats="")
        for step in range(start_step + 1, cfg.max_steps + 1):
            if kill_at is not None and step == kill_at[0]:
                os.kill(os.getpid(), kill_at[1])
            loss_value, train_psnr, extra = train_step(cfg, session, step, data.images, data.cameras, world)
            _check_finite(cfg, world, opened, session, step, loss_value, result.last_ckpt)
            validate_now = bool(data.val_idx) and step % cfg.val_every == 0
            if validate_now:
                value = validation_loss(session.model, data.cameras, data.images, data.val_idx, cfg, step) \
                    if world.is_main else 0.0
                extra["val_loss"] = ranks.from_rank0(world, value, "the validation loss")
                if early_stop_update(session.early, extra["val_loss"], step, cfg):
                    result.stopped_at, result.stopped_by = step, "early_stopping"
            session.trained_s = trained_before + time.perf_counter() - t0
            out_of_time = (cfg.max_minutes is not None and result.stopped_at is None and step < cfg.max_steps
                           and session.trained_s >= 60 * cfg.max_minutes)
            # the ranks agree on stopping: rank 0's clock, and a Ctrl-C / SIGTERM that any rank has seen
            out_of_time, interrupted = ranks.agree(world, out_of_time, sigint.raised)
            if out_of_time:
                result.stopped_at, result.stopped_by = step, "max_minutes"
            clock.tick(step, session)
            last = step == cfg.max_steps or result.stopped_at is not None
            evaluate_now = cfg.eval_every and step % cfg.eval_every == 0 and not last
            if world.is_main and (step % cfg.log_every == 0 or evaluate_now or validate_now or last):
                row = _log_row(cfg, session, step, loss_value, train_psnr, extra)
                if evaluate_now or last:
                    result.final_eval = evaluate(session.model, data.cameras, data.images, data.test_idx, cfg, step)
                    row.update(result.final_eval)
                row["elapsed_s"] = round(time.perf_counter() - t0, 3)
                metrics_file.write(json.dumps(row) + "\n")
                metrics_file.flush()
                bar.update(task, stats=stats_text(row))
            if step % cfg.checkpoint_every == 0 or last or interrupted:
                if world.is_main:
                    result.last_ckpt = save_checkpoint(ckpt_dir, step, session.payload(
                        opened.config, opened.record["distributed"]))
                    prune_checkpoints(ckpt_dir, cfg.keep_checkpoints)
                else:
                    result.last_ckpt = ckpt_dir / checkpoint_name(step)
            bar.update(task, completed=step)
            if _stopping(cfg, session, step, result):
                break
            if interrupted and step != cfg.max_steps:
                if world.is_main:
                    _write_status(opened, "interrupted", step=step)
                raise TrainingInterrupted(f"interrupted at step {step}; checkpoint written to {result.last_ckpt} "
                                          "(continue with --resume)")
    return result


def _check_finite(cfg: TrainConfig, world: World, opened: _Run, session: Session, step: int, loss_value: float,
                  last_ckpt: Path | None) -> None:
    if math.isfinite(loss_value) and _finite_params(session.optimizer):
        return
    what = "loss" if not math.isfinite(loss_value) else "parameters"
    good = f"last good checkpoint {last_ckpt}" if last_ckpt else "no checkpoint was written yet"
    if world.is_main:
        _write_status(opened, "failed", error=f"non-finite {what} at step {step}")
    raise UserError(f"training diverged: non-finite {what} at step {step}; {good} "
                    "(lower the learning rates, then --resume or --force)", opened.dir)


def _stopping(cfg: TrainConfig, session: Session, step: int, result: _Result) -> bool:
    """Whether the loop ends after ``step`` (early stopping or the time budget; a line says which)."""
    if result.stopped_by == "early_stopping":
        info(f"train: early stop at step {step}: validation loss has not improved for {cfg.patience} "
             f"checks (best {session.early['best']:.5f} at step {session.early['best_step']})")
        return True
    if result.stopped_by == "max_minutes":
        info(f"train: time budget of {cfg.max_minutes:g} min reached at step {step} of {cfg.max_steps}")
        return True
    return False


def _log_row(cfg: TrainConfig, session: Session, step: int, loss_value: float, train_psnr: float,
             extra: dict[str, Any]) -> dict[str, Any]:
    return {"step": step, "loss": loss_value, "train_psnr": train_psnr,
            "num_gaussians": session.model.num_gaussians,
            "sh_degree": sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree),
            "lr_means": session.optimizer.param_groups[0]["lr"], **extra, **session.model.log_values()}


def _finish(cfg: TrainConfig, world: World, opened: _Run, data: _Data, session: Session, result: _Result,
            t0: float) -> Path:
    """Rank 0: the final Gaussians, the model's files, and the manifest marked done."""
    from ..io.ply import write_gaussian_ply

    run_dir, record, final_eval = opened.dir, opened.record, result.final_eval
    ply = session.model.to_ply()
    if ply is not None:
        write_gaussian_ply(run_dir / POINT_CLOUD, ply)
    artifacts = session.model.artifacts()
    for file_name, content in artifacts.items():
        atomic.write_json(run_dir / file_name, content)
    record.update({
        "status": "done", "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "wall_s": round(time.perf_counter() - t0, 3),
        "outputs": {**({"point_cloud": POINT_CLOUD} if ply is not None else {}), "metrics": METRICS,
                    **{Path(n).stem: n for n in artifacts},
                    "checkpoint": str(result.last_ckpt.relative_to(run_dir)) if result.last_ckpt else None},
        "result": {"steps": result.stopped_at or cfg.max_steps, "stopped_by": result.stopped_by,
                   "train_s": round(session.trained_s, 3), "num_gaussians": session.model.num_gaussians,
                   **final_eval},
    })
    if data.val_idx:
        record["result"]["early_stopping"] = {
            "stopped_at": result.stopped_at, "best_val_loss": session.early["best"],
            "best_step": session.early["best_step"], "validation_views": [data.dataset.names[i] for i in data.val_idx]}
    atomic.write_json(run_dir / MANIFEST, record)
    world.barrier("the end of the run")
    psnr_text = f", test PSNR {final_eval['test_psnr']:.2f} dB" if final_eval.get("test_psnr") is not None else ""
    info(f"train: done, {size_text(session.model)}{psnr_text} → {run_dir}")
    return run_dir


# ---- one step ----
def train_step(cfg: TrainConfig, s: Session, step: int, images, cameras,
               world: World | None = None) -> tuple[float, float, dict[str, float]]:
    """One optimiser update over the step's views (or rays); returns (loss, train PSNR, the logged loss terms
    and render statistics), each the mean over the step's views on all ranks."""
    s.scheduler.set_step(step)
    if s.model.rays_per_step:
        return _ray_step(cfg, s, step, images)
    return _view_step(cfg, s, step, images, cameras, world or World())


def _ray_step(cfg: TrainConfig, s: Session, step: int, images: DeviceImages) -> tuple[float, float, dict]:
    """A batch of rays across the training views; the loss is NeRF's squared error (SSIM needs whole images)."""
    view_ids, pixels = s.sampler.next()
    space = loss_space(cfg.photo_space, images.encoding)
    target = images.at(view_ids, pixels)
    render = s.model.train_rays(view_ids, pixels)
    loss = mse(space(render.rgb), space(target))
    terms = {name: (1.0, mse(space(pred), space(target))) for name, pred in render.aux.items()}
    extra: dict[str, float] = {}
    loss = _with_terms(cfg, step, loss, terms, extra)
    loss_value = float(loss.detach())
    if not math.isfinite(loss_value):
        return loss_value, float("nan"), extra
    loss.backward()
    s.optimizer.step()
    s.optimizer.zero_grad(set_to_none=True)
    return loss_value, psnr(space(render.rgb.detach().clamp(0, 1)), space(target)), extra


def _view_step(cfg: TrainConfig, s: Session, step: int, images, cameras, world: World
               ) -> tuple[float, float, dict[str, float]]:
    """The step draws ``batch_size × ranks`` views; rank r renders its ``batch_size`` of them, one at a time,
    each adding the gradient of its loss / (views in the step) (gradient accumulation: one render's graph
    in memory at a time). The gradients and the density statistics are then summed over the ranks, so every
    rank takes the same Adam step and the same densify / prune decisions."""
    total = cfg.batch_size * world.size
    batch = [s.sampler.next() for _ in range(total)]  # the same draw on every rank
    first = world.rank * cfg.batch_size
    sh_degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    stats = s.strategy is not None and s.strategy.cfg.collects_stats(step)
    if total > 1:
        before = [b.clone() for b in s.model.shared_buffers()] if world.distributed else []
        s.model.begin_batch(total)
    space = loss_space(cfg.photo_space, images.encoding)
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
        photo = s.model.photo(render, index)  # the render through the view's appearance, if it has one
        loss, _, _ = photometric_loss(space(photo), space(target))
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
        psnr_sum += psnr(space(photo.detach().clamp(0, 1)), space(target))
    if total > 1:
        s.model.end_batch()
        if before:
            ranks.merge_buffers(world, before, s.model.shared_buffers(), step)
    loss_sum, psnr_sum, failed, sums = ranks.sum_step(world, loss_sum, psnr_sum, failed, sums, step)
    extra = {k: v / total for k, v in sums.items()}  # x / 1 is x exactly: one-view steps are unchanged
    if failed:
        s.optimizer.zero_grad(set_to_none=True)
        return float("nan"), float("nan"), extra
    all_reduce_gradients(world, parameters(s.optimizer))
    if stats:
        s.strategy.add_statistics(*ranks.sum_statistics(world, view_stats, step))
    s.optimizer.step()
    s.optimizer.zero_grad(set_to_none=True)
    if s.strategy is not None:
        done = s.strategy.step_post_optimizer(step, s.model.gaussians, s.optimizer, s.split_generator)
        if done and world.distributed:
            ranks.check_ranks_agree(world, s, step)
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


# ---- small helpers ----
def _finite_params(optimizer: torch.optim.Optimizer) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in parameters(optimizer))


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _write_status(opened: _Run, status: str, **extra) -> None:
    atomic.write_json(opened.dir / MANIFEST, {**opened.record, "status": status, **extra})
