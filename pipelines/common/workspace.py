"""Finding things in a workspace: the train run a later stage works on, the input photos' ground truth."""

from __future__ import annotations

from pathlib import Path

from .errors import UserError
from .stage import MANIFEST, read_manifest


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


def default_gt_dir(work: Path) -> tuple[Path | None, str | None]:
    """The ``gt/`` folder beside the photos calibrate read (the layout ``synth`` writes), and why it is not
    used when it is not: ground truth is pixel-aligned with the scene's own cameras, so it scores a run
    only when calibrate imported the scene's model (``--colmap``); SfM poses are in a frame of their own
    and the undistorted images are cropped."""
    manifest = read_manifest(Path(work) / "calibrate") or {}
    config = manifest.get("config") or {}
    images = config.get("images")
    if not images or not (Path(images).parent / "gt").is_dir():
        return None, None
    gt = Path(images).parent / "gt"
    if config.get("colmap") is None:
        return None, (f"{gt} not used: the poses come from SfM, not from the scene's own model, so the ground "
                      "truth is not aligned with them (calibrate --colmap imports the model; --gt forces it)")
    return gt, None
