"""A train run as later stages read it: ``WORK/train/<run>/`` with its manifest, checkpoints and metrics.

    manifest.json             status "running" while training, "done" at the end (inputs, config, outputs)
    ckpts/step-XXXXXXXXX.pt   checkpoints every ``checkpoint_every`` steps and at the end
    metrics.jsonl             one JSON object per logged step (step, loss, num_gaussians, ... test_psnr)
    point_cloud.ply           the final Gaussians in the 3DGS layout (models with Gaussians)
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch

from ..common import atomic
from ..common.checkpoint import latest_checkpoint, load_checkpoint
from ..common.errors import UserError
from ..common.stage import MANIFEST, read_manifest
from .config import TrainConfig, config_from_record, model_spec

METRICS = "metrics.jsonl"
POINT_CLOUD = "point_cloud.ply"
CKPT_DIR = "ckpts"


def train_runs(work: Path) -> list[str]:
    """Names of the folders in WORK/train/ that hold a train manifest, sorted."""
    root = Path(work) / "train"
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / MANIFEST).exists())


def find_run(work: Path, name: str | None) -> Path:
    """WORK/train/<name>/ of a finished run. Without a name: the only run, or the newest finished one.

    One-line errors for a workspace without runs, an unknown name, or a run that has not finished."""
    work = Path(work)
    names = train_runs(work)
    if not names:
        raise UserError("no train run here (run `scatter-recon train` first)", work / "train")
    if name is None:
        finished = [n for n in names if (read_manifest(work / "train" / n) or {}).get("status") == "done"]
        if not finished:
            raise UserError(f"no finished train run here (runs: {', '.join(names)}); finish one with "
                            "`scatter-recon train --resume`", work / "train")
        name = max(finished, key=lambda n: (work / "train" / n / MANIFEST).stat().st_mtime)
    elif name not in names:
        raise UserError(f"no train run named {name!r} (runs here: {', '.join(names)})", work / "train")
    run_dir = work / "train" / name
    status = (read_manifest(run_dir) or {}).get("status")
    if status != "done":
        raise UserError(f"the run has not finished (status {status!r}); continue it with "
                        f"`scatter-recon train {work} --run {name} --resume`", run_dir)
    return run_dir


def run_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint of a run (None before the first)."""
    return latest_checkpoint(Path(run_dir) / CKPT_DIR)


def load_run(run_dir: Path, device: torch.device | str = "cpu", *, load_images: bool = True):
    """(model, dataset, cfg, step) of a finished or checkpointed run, from its newest checkpoint
    (``load_images=False``: the dataset without its photos, for rendering only)."""
    from ..io.ply import read_gaussian_ply
    from ..scene.dataset import load_dataset

    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    if manifest is None:
        raise UserError(f"not a train run (no {MANIFEST})", run_dir)
    ckpt = run_checkpoint(run_dir)
    if ckpt is None:
        raise UserError("the run has no checkpoint yet", run_dir)
    cfg: TrainConfig = config_from_record(manifest["config"], run_dir.parent.parent)  # WORK/train/<run>
    work = Path(cfg.work)
    dataset = load_dataset(work / "calibrate", downscale=cfg.downscale, load_images=load_images)
    build_cfg = cfg
    if cfg.model_options is not None:  # the checkpoint replaces whatever the start estimates from the photos
        build_cfg = replace(cfg, model_options=cfg.model_options.for_checkpoint())
    model = model_spec(cfg.model).build(read_gaussian_ply(work / "seed" / "gaussians_init.ply"), dataset, build_cfg)
    data = load_checkpoint(ckpt)
    model.to(device)
    model.load_state_dict(data["model"])
    return model, dataset, cfg, int(data["step"])


def truncate_metrics(path: Path, step: int) -> None:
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
