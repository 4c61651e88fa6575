"""`scatter-recon dehaze`."""

from __future__ import annotations

from pathlib import Path

import click

from ..options import encoding_opt, force_opt, images_arg, medium_opt, output_opt


@click.command("dehaze")
@images_arg
@output_opt("out", "Output folder (restored/, transmission/, airlight.json, manifest.json).")
@medium_opt("fog: one transmission for all channels; water: per-channel, t_c = t_B^(β_c/β_B).", default="fog")
@click.option("--t-min", type=float, default=0.1, show_default=True,
              help="Lowest transmission allowed (keeps the restoration from amplifying noise).")
@click.option("--skip-bad", is_flag=True, help="Skip unreadable images with a warning instead of failing.")
@encoding_opt
@force_opt
def command(images: Path, out: Path, medium_kind: str, t_min: float, skip_bad: bool, encoding: str,
            force: bool) -> None:
    """Single-image haze-lines on every photo in IMAGES (a folder, or one photo), written to OUT.

    Per photo: the airlight (Berman et al., ICCP 2017; water: the veiling light), the transmission
    (non-local haze-lines, CVPR 2016; water: TPAMI 2020 with the attenuation ratios chosen by a
    grey-world test) and the restored image J = (I − A(1 − t)) / t. Writes OUT/restored/<name>.png,
    OUT/transmission/<name>.npy (float32 H×W×3) and .png, OUT/airlight.json.

    \b
    Examples:
      scatter-recon dehaze sample_data/fog/images -o work/dehaze-fog
      scatter-recon dehaze photos/ -o out/ --medium water --skip-bad
      scatter-recon dehaze photos/IMG_0042.jpg -o out/ --t-min 0.2
    """
    from pipelines.dehaze import DehazeConfig, run

    run(DehazeConfig(images=images, out=out, medium=medium_kind, t_min=t_min, skip_bad=skip_bad, force=force,
                     encoding=encoding))
