"""Progress display: a bar per stage with ok / rejected / failed counts and ETA."""

from __future__ import annotations

import collections

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class StageProgress:
    """Context manager showing one bar per stage on stderr; silent when quiet."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.counts: dict = {}
        self._p = Progress(
            TextColumn("[bold]{task.description:<12}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[tally]}"),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            disable=quiet,
        )

    def __enter__(self):
        self._p.start()
        return self

    def __exit__(self, *exc):
        self._p.stop()

    @staticmethod
    def _tally(c, skipped: int) -> str:
        return (
            f"[green]ok {c['ok']}[/] [yellow]rejected {c['rejected']}[/] [red]failed {c['failed']}[/] "
            f"[dim]done before {skipped}[/]"
        )

    def start(self, stage: str, total: int, skipped: int):
        c = collections.Counter()
        task = self._p.add_task(stage, total=total, tally=self._tally(c, skipped))
        self.counts[task] = (c, skipped)
        return task

    def advance(self, task, status: str) -> None:
        c, skipped = self.counts[task]
        c[status] += 1
        self._p.update(task, advance=1, tally=self._tally(c, skipped))

    def stop(self, task) -> None:
        self._p.refresh()
