"""`scatter-recon view`."""

from __future__ import annotations

from pathlib import Path

import click

from ..options import backend_opt, threads_opt, trained_run_opt, workspace_arg


@click.command("view")
@workspace_arg()
@trained_run_opt
@click.option("--port", type=int, default=8080, show_default=True, help="Port to serve the viewer on.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on: 0.0.0.0 to open it from another machine.")
@click.option("--max-size", type=int, default=0, show_default=True,
              help="Long side in pixels of the image once the camera rests (0: that of the training photos).")
@click.option("--preview-scale", type=float, default=0.5, show_default=True,
              help="Side of the image while the camera moves, against the resting one.")
@backend_opt()
@threads_opt
def command(work: Path, run_name: str | None, port: int, host: str, max_size: int, preview_scale: float,
            backend: str, num_threads: int | None) -> None:
    """Walk through a trained run in the browser: rgb (with a slider that takes the medium away), clean,
    medium, depth and transmission, the training cameras and the SfM points. Prints the address to open;
    Ctrl-C stops it. "Save view" writes every mode of the current view to WORK/view/.

    \b
    Examples:
      scatter-recon view work/
      scatter-recon view work/ --run hybrid --host 0.0.0.0 --port 8081
    """
    import torch

    from pipelines.view import ViewConfig, run

    if num_threads:
        torch.set_num_threads(num_threads)
    run(ViewConfig(work=work, run_name=run_name, host=host, port=port, backend=backend, max_size=max_size,
                   preview_scale=preview_scale))
