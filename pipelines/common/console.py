"""One rich console for the whole tool, and the progress bar every long loop uses."""

from __future__ import annotations

import logging

from rich.console import Console
from rich.markup import escape
from rich.text import Text
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

# Status and tables go to stderr so that stdout stays clean for piping.
console = Console(stderr=True, highlight=False)
log = logging.getLogger("scatter_recon")

_verbosity = 0


def set_verbosity(level: int) -> None:
    """-q → -1, default 0, -v → 1, -vv → 2."""
    global _verbosity
    _verbosity = level
    console.quiet = level < 0
    logging.basicConfig(level=logging.DEBUG if level >= 2 else logging.INFO if level >= 1 else logging.WARNING)


def verbosity() -> int:
    return _verbosity


def info(message: str) -> None:
    console.print(message, soft_wrap=True)


def always(message: str) -> None:
    """A line shown even with -q (what a user cannot do without: the address a server listens on)."""
    quiet = console.quiet
    console.quiet = False
    console.print(message, soft_wrap=True)
    console.quiet = quiet


def warn(message: str) -> None:
    # Warnings are shown even with -q.
    quiet = console.quiet
    console.quiet = False
    console.print(f"[yellow]warning:[/yellow] {escape(message)}", soft_wrap=True)
    console.quiet = quiet


class RateColumn(ProgressColumn):
    """Items per second (rich's own speed column counts bytes)."""

    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("-- it/s" if speed is None else f"{speed:.2f} it/s", style="progress.data.speed")


class StageProgress(Progress):
    """A Progress whose tasks may carry a ``stats`` field (loss, PSNR, ...) shown on a line of its own,
    so that a narrow terminal never squeezes the bar, the rate or the ETA."""

    def get_renderables(self):
        yield self.make_tasks_table(self.tasks)
        for task in self.tasks:
            stats = task.fields.get("stats")
            if stats:
                yield Text(f"  {stats}", style="dim")


def progress(*extra_columns) -> Progress:
    """A progress bar with count, rate and ETA (``with progress() as p: t = p.add_task(...)``).

    ``p.add_task(..., stats="...")`` / ``p.update(task, stats="...")`` show a line of stage statistics.
    """
    return StageProgress(
        TextColumn("[bold]{task.description}"),
        BarColumn(bar_width=20),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        *extra_columns,  # stage-specific fields (loss, PSNR, ...) last: a narrow terminal cuts them first
        console=console,
        transient=False,
        disable=console.quiet,
    )
