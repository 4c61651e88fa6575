"""`scatter-recon render`."""

from __future__ import annotations

from pathlib import Path

import click

from ..options import backend_opt, force_opt, threads_opt, trained_run_opt, workspace_arg


@click.command("render")
@workspace_arg()
@trained_run_opt
@click.option("--split", type=click.Choice(["test", "train", "all"]), default="test", show_default=True,
              help="Which calibrated views to render.")
@click.option("--path", "camera_path", type=click.Choice(["orbit", "interp", "none"]), default="orbit",
              show_default=True,
              help="Video camera path: a circle fitted to the camera centres, a smooth path through the "
                   "training cameras in order, or no video.")
@click.option("--frames", type=int, default=120, show_default=True, help="Frames of the video.")
@click.option("--fps", type=float, default=30.0, show_default=True, help="Frame rate of the video.")
@click.option("--medium-resolution", type=int, default=64, show_default=True,
              help="Nodes per axis of the medium grid in medium.npz.")
@click.option("--format", "export_format", type=click.Choice(["3dgs", "nerfstudio"]), default="3dgs",
              show_default=True,
              help="nerfstudio: also transforms.json beside the PLY (the cameras in nerfstudio's layout, "
                   "ply_file_path, the held-out split), to open the run in nerfstudio or gsplat tools.")
@backend_opt()
@threads_opt
@force_opt
def command(work: Path, run_name: str | None, split: str, camera_path: str, frames: int, fps: float,
            medium_resolution: int, export_format: str, backend: str, num_threads: int | None,
            force: bool) -> None:
    """Render a trained run into WORK/render/NAME/: images with and without the medium, medium, depth,
    transmission and alpha per view, a video, the Gaussians (PLY) and the medium grid (NPZ).

    \b
    Examples:
      scatter-recon render work/
      scatter-recon render work/ --run full --split all --path interp --frames 240
      scatter-recon render work/ --format nerfstudio
    """
    import torch

    from pipelines.render import RenderConfig, run

    if num_threads:
        torch.set_num_threads(num_threads)
    run(RenderConfig(work=work, run_name=run_name, split=split, path=camera_path, frames=frames, fps=fps,
                     medium_resolution=medium_resolution, backend=backend, force=force,
                     export_format=export_format))
