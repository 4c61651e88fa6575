"""What the loop prints beside its progress bar: the size of the model, the bar's statistics, and the
expected training time once the rate settles."""

from __future__ import annotations

import time
from typing import Any

from ..common.console import info
from .config import TrainConfig

FORECAST_STEPS = 10  # steps timed (after the first) for the expected training time
FORECAST_MIN_LEFT = 100  # ... printed when at least this many steps are left


class Clock:
    """The expected training time, printed once the rate settles: the clock starts after the first step
    (which also builds kernels) and again when density control ends, from where the number of Gaussians,
    and so the rate, stays put."""

    def __init__(self, cfg: TrainConfig, start_step: int):
        self.cfg = cfg
        self.starts = {start_step + 1}
        if cfg.densify.enabled and start_step + 1 < cfg.densify.refine_stop < cfg.max_steps:
            self.starts.add(cfg.densify.refine_stop)
        self.t = None

    def tick(self, step: int, session) -> None:  # session: train.session.Session
        if step in self.starts:
            self.t = time.perf_counter()
        elif step - FORECAST_STEPS in self.starts and self.cfg.max_steps - step >= FORECAST_MIN_LEFT:
            rate = FORECAST_STEPS / max(time.perf_counter() - self.t, 1e-9)
            forecast(self.cfg, step, rate, size_text(session.model))


def forecast(cfg: TrainConfig, step: int, rate: float, size: str) -> None:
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


def size_text(model) -> str:
    """"N Gaussians", or the parameter count of a model without Gaussians."""
    if model.gaussians is not None:
        return f"{model.num_gaussians} Gaussians"
    return f"{model.num_parameters} network parameters, {model.rays_per_step} rays per step"


def stats_text(row: dict[str, Any]) -> str:
    text = f"loss {row['loss']:.4f}  PSNR {row['train_psnr']:.2f}  N {row['num_gaussians']}"
    if row.get("test_psnr") is not None:
        text += f"  test {row['test_psnr']:.2f} dB"
    return text
