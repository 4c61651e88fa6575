"""Option decorators shared by several commands (rasterio's rio/options.py pattern)."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.common.media import MEDIA
from pipelines.raster.api import BACKENDS

force_opt = click.option(
    "--force", is_flag=True, help="Re-run the stage even if its inputs and config are unchanged."
)
overwrite_opt = click.option(
    "--overwrite", is_flag=True, help="Replace an existing output folder."
)
encoding_opt = click.option(
    "--encoding", type=click.Choice(["auto", "srgb", "linear"]), default="auto", show_default=True,
    help="How the photos' values relate to light: srgb (nearly every JPEG and PNG; decoded to linear light for "
         "the medium's law and encoded back in every image written), linear (values already in linear "
         "light), auto (what a synth scene's metadata.json beside IMAGES says, else srgb). Recorded in "
         "calibrate/metadata.json and read by every later stage.")
seed_opt = click.option("--seed", type=int, default=0, show_default=True, help="Random seed (recorded).")


def backend_opt(help: str = "Rasterizer: native CPU kernel, plain-torch twin (slow), gsplat on CUDA, or auto "
                            "(CUDA when present)."):
    return click.option("--backend", type=click.Choice(BACKENDS), default="auto", show_default=True, help=help)


def medium_opt(help: str, default: str | None = None):
    """``--medium fog|water`` (passed to the command as ``medium_kind``)."""
    return click.option("--medium", "medium_kind", type=click.Choice(MEDIA), default=default,
                        show_default=default is not None, help=help)


trained_run_opt = click.option(
    "--run", "run_name", default=None, metavar="NAME",
    help="Train run WORK/train/NAME (default: the only, or newest finished, run).",
)
threads_opt = click.option(
    "--num-threads", type=int, default=None, help="CPU threads (default: all cores)."
)


images_arg = click.argument("images", type=click.Path(path_type=Path), metavar="IMAGES")


def output_opt(dest: str, help: str):
    """The required ``-o/--output`` folder, passed to the command as ``dest``."""
    return click.option("-o", "--output", dest, type=click.Path(file_okay=False, path_type=Path), required=True,
                        help=help)


def workspace_arg(exists: bool = False):
    return click.argument(
        "work", type=click.Path(file_okay=False, path_type=Path, exists=exists), metavar="WORK"
    )
