"""Entry point: ``scatter-recon [-v|-q] [--debug] COMMAND ...``."""

from __future__ import annotations

import importlib
import os
import sys

import click

from pipelines import __version__

# Each name is a module in scattercli.commands exposing a click command called ``command``.
COMMANDS = ("run", "calibrate", "seed", "train", "render", "eval", "view", "bench", "synth", "dehaze")


def _echo_error(exc) -> bool:
    """Whether this process prints a UserError. A rank other than 0 of a distributed run stays silent about
    errors that every rank meets alike (a bad option, a refused resume: rank 0 says it); it reports only a
    lost collective, which is its own."""
    from pipelines.common.distributed import RankLost, env_world
    from pipelines.common.errors import UserError

    try:
        rank, size, _ = env_world()
    except UserError:
        return True
    return size == 1 or rank == 0 or isinstance(exc, RankLost)


class ScatterGroup(click.Group):
    """Turns library errors into one line and an exit code; ``--debug`` shows the traceback."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        ctx.meta["scatter.argv"] = list(args)  # the command line as given (train --devices re-launches it)
        return super().parse_args(ctx, args)

    def invoke(self, ctx: click.Context):
        from rich.markup import escape

        from pipelines.common.console import console
        from pipelines.common.errors import UserError

        try:
            return super().invoke(ctx)
        except UserError as exc:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            if _echo_error(exc):
                console.quiet = False
                console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
            sys.exit(exc.exit_code)
        except KeyboardInterrupt:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            console.print("[red]interrupted[/red]")
            # The stage has already discarded its staging folder. Skip interpreter shutdown: pycolmap
            # reacts to Ctrl-C in its own threads, and Python's ending of a thread still inside C++ at
            # shutdown aborts the process with a stack dump.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort, SystemExit):
            raise
        except Exception as exc:  # a bug: still one line unless --debug
            if ctx.obj and ctx.obj.get("debug"):
                raise
            console.quiet = False
            rank = os.environ.get("RANK") if os.environ.get("WORLD_SIZE", "1") not in ("", "1") else None
            console.print(
                f"[red]internal error:[/red] {f'rank {rank}: ' if rank else ''}{type(exc).__name__}: {escape(str(exc))} "
                "(re-run with --debug for the traceback)",
                soft_wrap=True,
            )
            sys.exit(1)


@click.group(
    cls=ScatterGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.version_option(__version__, "--version", prog_name="scatter-recon")
@click.option("-v", "--verbose", count=True, help="More output (-vv for debug logs).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool, debug: bool) -> None:
    """Reconstruct scenes photographed through fog, haze or water.

    \b
    Stages (each writes WORK/<stage>/manifest.json and is skipped when up to date):
      run        all of the stages below in one go, resuming where it stopped
      calibrate  camera poses from photos (pycolmap) or an existing COLMAP model
      seed       cleaned SfM point cloud and initial Gaussians (open3d)
      train      nerf, 3dgs, hybrid (Gaussians + medium) or full (+ the consistency terms)
      render     images with and without the medium, depth, video, PLY, medium grid
      eval       PSNR/SSIM/LPIPS, ΔPSNR, colour and depth variance, report.html
      bench      every model of the paper's tables on one scene, and the tables
    Tools: synth (synthetic foggy/underwater scenes with ground truth), dehaze (single-image haze-lines).

    \b
    Example, the whole chain:
      scatter-recon run photos/ -o work/ --model full
    or stage by stage:
      scatter-recon calibrate photos/ -o work/ && scatter-recon seed work/ &&
      scatter-recon train work/ --model full && scatter-recon render work/ && scatter-recon eval work/
    """
    from pipelines.common.console import set_verbosity

    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    set_verbosity(-1 if quiet else verbose)


for _name in COMMANDS:
    cli.add_command(importlib.import_module(f"scattercli.commands.{_name}").command)


def main() -> None:
    if os.environ.get("WORLD_SIZE", "1") not in ("", "1"):
        _main_rank()
    cli(obj={})


def _main_rank() -> None:
    """A rank of a distributed run that finished ends without interpreter shutdown. gloo's worker threads
    may still be destroying the last collective's work, whose tensors need the GIL to be freed; once the
    interpreter is finalising, CPython ends such a thread with pthread_exit, whose unwinding through a C++
    destructor aborts the rank (SIGABRT, "terminate called without an active exception", after "train:
    done": seen about once in ten 2-rank runs). Every file of the run is written and closed by then, so the
    rank flushes its output and leaves. A rank that failed exits the usual way, so that torchrun still sees
    the rank that failed first as the first failure (a quick exit here would race it)."""
    try:
        cli(obj={})
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if code != 0:
            raise
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

if __name__ == "__main__":
    main()
