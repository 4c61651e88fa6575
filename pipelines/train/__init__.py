"""Stage `train`: optimise a model (``--model``) against the calibrated photos.

Writes ``WORK/train/<run>/`` (`runs` describes it). Unlike one-shot stages, training writes in place so
that it can be resumed: ``resume`` continues from the newest checkpoint; with the same config, on the CPU,
the result is bitwise the run that was never stopped (the checkpoint holds parameters, Adam moments, the
lr schedule, the density-control state and every RNG). Steps count from 1; step s is the s-th optimiser
update. Early stopping (``patience`` > 0, by default from 5000 steps on): ``val_views`` training views are
held out of training, and the run stops, as if finished, when their photometric loss has not improved for
``patience`` checks after density control; the manifest's result records where and why.

    config.py      TrainConfig, the device budgets, resolution and checks, the run record
    runs.py        what later stages read: finding a run, its checkpoints, loading its model
    loop.py        the loop every model shares (`run`), one step, the run folder's lifecycle
    session.py     what a checkpoint holds (model, Adam, schedule, density control, samplers, RNGs)
    validation.py  test PSNR during training, the validation loss, early stopping
    distributed.py what the ranks exchange beyond the gradients
"""

from .config import BUDGETS, TrainConfig, comparable_config, default_budget, resolve, sh_degree_at, training_device
from .loop import run
from .runs import CKPT_DIR, METRICS, load_run

__all__ = ["BUDGETS", "CKPT_DIR", "METRICS", "TrainConfig", "comparable_config", "default_budget", "load_run",
           "resolve", "run", "sh_degree_at", "training_device"]
