"""`scatter-recon seed`."""

from __future__ import annotations

from pathlib import Path

import click

from ..options import force_opt, workspace_arg


@click.command("seed")
@workspace_arg()
@click.option("--nb-neighbors", type=int, default=20, show_default=True,
              help="Statistical outlier removal: neighbours per point.")
@click.option("--std-ratio", type=float, default=2.0, show_default=True,
              help="Statistical outlier removal: keep points within this many standard deviations.")
@click.option("--voxel-size", type=float, default=0.0, show_default=True,
              help="Voxel down-sampling, as a fraction of the scene radius (0: off).")
@click.option("--sh-degree", type=click.IntRange(0, 3), default=3, show_default=True,
              help="SH degree of the f_rest_* attributes written (all zero at start).")
@click.option("--min-track-length", type=int, default=2, show_default=True,
              help="Use SfM points seen in at least this many images.")
@force_opt
def command(work: Path, nb_neighbors: int, std_ratio: float, voxel_size: float, sh_degree: int,
            min_track_length: int, force: bool) -> None:
    """Cleaned SfM point cloud and initial Gaussians, written to WORK/seed/.

    Needs a finished `calibrate` in WORK. Writes points.ply and gaussians_init.ply (standard 3DGS
    layout: any 3DGS viewer opens it).

    \b
    Examples:
      scatter-recon seed work/
      scatter-recon seed work/ --voxel-size 0.01 --std-ratio 1.5
    """
    from pipelines.seed import SeedConfig, run

    run(SeedConfig(work=work, nb_neighbors=nb_neighbors, std_ratio=std_ratio, voxel_size=voxel_size,
                   sh_degree=sh_degree, min_track_length=min_track_length, force=force))
