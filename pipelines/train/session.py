"""Everything a training run mutates, in one place so that a checkpoint saves and restores it whole:
the model, Adam and its learning-rate schedule, density control, the view (or ray) sampler, the RNGs,
early stopping; and the Ctrl-C flag the loop polls."""

from __future__ import annotations

import math
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .. import __version__
from ..common.checkpoint import global_rng_states, load_checkpoint, set_global_rng_states
from ..common.distributed import World
from ..common.errors import UserError
from ..model.base import Model
from ..model.gaussians import scene_extent
from ..model.strategy import DensityStrategy
from ..scene.rays import RaySampler, ViewSampler
from .config import TrainConfig, upgrade_record


class ExponentialDecay:
    """lr(s) = lr · (lr_final / lr)^(s / max_steps) for groups with ``lr_final``; others stay constant. A
    group with ``hold_steps`` runs at ``hold_scale`` times that for its first ``hold_steps`` steps (a model's
    parameters that must wait while others settle)."""

    def __init__(self, optimizer: torch.optim.Optimizer, max_steps: int):
        self.optimizer = optimizer
        self.max_steps = max_steps
        self.base = [(g["lr"], g.get("lr_final")) for g in optimizer.param_groups]
        self.hold = [(int(g.get("hold_steps", 0)), float(g.get("hold_scale", 1.0))) for g in optimizer.param_groups]
        self.last_step = 0

    def set_step(self, step: int) -> None:
        t = min(max(step / self.max_steps, 0.0), 1.0)
        for group, (lr, lr_final), (hold, scale) in zip(self.optimizer.param_groups, self.base, self.hold):
            rate = lr if lr_final is None else math.exp((1 - t) * math.log(lr) + t * math.log(lr_final))
            group["lr"] = rate * scale if step < hold else rate
        self.last_step = step

    def state_dict(self) -> dict[str, Any]:
        return {"last_step": self.last_step, "max_steps": self.max_steps,
                "base": [[lr, lr_final] for lr, lr_final in self.base]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.max_steps = int(state["max_steps"])
        self.base = [(lr, lr_final) for lr, lr_final in state["base"]]
        self.set_step(int(state["last_step"]))


class SigintFlag:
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


def parameters(optimizer: torch.optim.Optimizer) -> list[torch.Tensor]:
    return [p for group in optimizer.param_groups for p in group["params"]]


@dataclass
class Session:
    """Everything the loop mutates, gathered so that checkpoints save and restore it in one place."""

    model: Model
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


def make_optimizer(model: Model) -> torch.optim.Adam:
    """Adam over the model's groups (learning rates come from the schedule). PyTorch's fused kernel where every
    parameter allows it (floating point, on the CPU or CUDA): the same update in one pass over all parameters
    instead of a dozen elementwise operations per tensor: on the CPU, for the medium's 32³ grid and 1.7k
    Gaussians, 0.76 ms a step against 4.6 ms (2 threads)."""
    groups = model.param_groups()
    params = [p for g in groups for p in g["params"]]
    fused = bool(params) and all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params) \
        and len({p.device for p in params}) == 1
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15, fused=fused or None)


def new_session(cfg: TrainConfig, model: Model, dataset, train_idx: list[int]) -> Session:
    optimizer = make_optimizer(model)
    scheduler = ExponentialDecay(optimizer, cfg.max_steps)
    strategy = None
    if model.gaussians is not None and cfg.densify.enabled:
        strategy = DensityStrategy(cfg.densify, scene_extent(dataset), model.num_gaussians,
                                   device=model.gaussians["means"].device)
    if model.rays_per_step:
        sizes = [(int(dataset.views[i].width), int(dataset.views[i].height)) for i in train_idx]
        sampler = RaySampler(train_idx, sizes, model.rays_per_step, cfg.seed)
    else:
        sampler = ViewSampler(train_idx, cfg.seed)
    return Session(model=model, optimizer=optimizer, scheduler=scheduler, strategy=strategy, sampler=sampler,
                   split_generator=torch.Generator().manual_seed(cfg.seed + 1))


def restore(session: Session, cfg: TrainConfig, path: Path, config: dict[str, Any]) -> int:
    """Load checkpoint ``path`` into ``session`` (its config must be ``config``); returns its step."""
    data = load_checkpoint(path)
    if upgrade_record(data.get("config")) != config:
        raise UserError("checkpoint was written with another config; --force starts over", path)
    if data.get("model_name") != session.model.name:
        raise UserError(f"checkpoint holds model {data.get('model_name')!r}, not {session.model.name!r}", path)
    session.model.load_state_dict(data["model"])
    # parameters were replaced, so the optimiser is rebuilt on them before its state is loaded
    session.optimizer = make_optimizer(session.model)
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
