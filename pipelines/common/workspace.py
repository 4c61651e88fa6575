"""Finding things in a workspace: the input photos' ground truth (train runs: `pipelines.train.runs`)."""

from __future__ import annotations

from pathlib import Path

from .stage import read_manifest


def default_gt_dir(work: Path) -> tuple[Path | None, str | None]:
    """The ``gt/`` folder beside the photos calibrate read (the layout ``synth`` writes), and why it is not
    used when it is not: ground truth is pixel-aligned with the scene's own cameras, so it scores a run
    only when calibrate imported the scene's poses (``--colmap``, ``--llff``, ``--transforms``); SfM poses are in a frame of their own
    and the undistorted images are cropped."""
    manifest = read_manifest(Path(work) / "calibrate") or {}
    config = manifest.get("config") or {}
    images = config.get("images")
    if not images or not (Path(images).parent / "gt").is_dir():
        return None, None
    gt = Path(images).parent / "gt"
    if all(config.get(key) is None for key in ("colmap", "llff", "transforms")):
        return None, (f"{gt} not used: the poses come from SfM, not from the scene's own model, so the ground "
                      "truth is not aligned with them (calibrate --colmap, --llff or --transforms imports the "
                      "scene's poses; --gt forces it)")
    return gt, None
