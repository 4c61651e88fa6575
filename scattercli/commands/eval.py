"""`scatter-recon eval`."""

from __future__ import annotations

from pathlib import Path

import click

from ..options import backend_opt, force_opt, threads_opt, trained_run_opt, workspace_arg


@click.command("eval")
@workspace_arg()
@trained_run_opt
@click.option("--gt", "gt_dir", type=click.Path(path_type=Path), default=None,
              help="Ground truth in the layout synth writes (clean/, depth/, medium.json) [gt/ beside the photos].")
@click.option("--compare", "compare_runs", multiple=True, metavar="RUN",
              help="Evaluate these runs and write one table of them side by side (repeat, or RUN,RUN,...).")
@click.option("--lpips/--no-lpips", default=True, show_default=True, help="Compute LPIPS (AlexNet).")
@click.option("--min-views", type=int, default=3, show_default=True,
              help="Consistency metrics over SfM anchors seen in at least this many views.")
@backend_opt()
@threads_opt
@force_opt
def command(work: Path, run_name: str | None, gt_dir: Path | None, compare_runs: tuple[str, ...], lpips: bool,
            min_views: int, backend: str, num_threads: int | None, force: bool) -> None:
    """Score a trained run (PSNR, SSIM, LPIPS, ΔPSNR, colour and depth variance; ground-truth metrics when
    there is ground truth) into WORK/eval/NAME/ with a report page.

    \b
    Examples:
      scatter-recon eval work/
      scatter-recon eval work/ --run full --gt scene/gt
      scatter-recon eval work/ --compare 3dgs,hybrid,full
    """
    import torch

    from pipelines.common.console import console, info
    from pipelines.evaluate import EvalConfig, compare, run

    if num_threads:
        torch.set_num_threads(num_threads)
    options = {"gt": gt_dir, "lpips": lpips, "min_views": min_views, "backend": backend, "force": force}
    if compare_runs:
        if run_name is not None:
            raise click.UsageError("--run and --compare do not go together")
        names = [n for item in compare_runs for n in item.split(",") if n]
        table = compare(work, names, **options)
        console.print(table.read_text(encoding="utf-8"), markup=False, highlight=False)
        info(f"eval: comparison of {', '.join(names)} → {table} (and compare.json)")
        return
    run(EvalConfig(work=work, run_name=run_name, **options))
