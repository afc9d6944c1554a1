"""Progress for long loops, on stderr: a bar on a terminal; off one (a log, CI), the runtime's plain
line at every tenth of the work (and at least every 30 s), so a long job shows it is alive."""

from __future__ import annotations

import sys

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from reference_runtime.io.streaming import Progress as LineProgress


def frame_progress(items, description: str, total: int | None = None):
    total = len(items) if total is None else total
    if not sys.stderr.isatty():
        lines = LineProgress(total, description, unit="")
        for done, item in enumerate(items, 1):
            yield item
            lines.update(done)
        return
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, transient=True, console=None) as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)
