"""What a sweep or a study shows while it runs: a rich progress line (done, running, failed,
ETA) on a terminal, and one plain line per finished or failed job everywhere."""

from __future__ import annotations

import math
import statistics
import sys
from collections.abc import Sequence

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn


def eta_seconds(done_durations: Sequence[float], running_elapsed: Sequence[float], pending: int,
                workers: int) -> float | None:
    """Seconds until the sweep ends if every job takes the mean time of the finished ones:
    the running jobs' remaining time plus the pending jobs', shared by the workers.
    None until a job has finished."""
    if not done_durations:
        return None
    mean = statistics.fmean(done_durations)
    left = sum(max(mean - e, 0.0) for e in running_elapsed) + pending * mean
    return left / max(1, min(workers, pending + len(running_elapsed)))


def format_duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class ProgressDisplay:
    def __init__(self, name: str, total: int, live: bool | None = None,
                 console: Console | None = None):
        self.console = console or Console(stderr=True)
        self.live = self.console.is_terminal if live is None else live
        self._progress = None
        if self.live:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("running {task.fields[running]}  failed {task.fields[failed]}"
                           "  ETA {task.fields[eta]}"),
                TimeElapsedColumn(), console=self.console)
            self._task = self._progress.add_task(name, total=total, running=0, failed=0, eta="?")

    def __enter__(self) -> ProgressDisplay:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.stop()

    def update(self, done: int, running: int, failed: int, eta: float | None) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=done, running=running, failed=failed,
                                  eta=format_duration(eta))

    def message(self, text: str) -> None:
        self.console.print(text, highlight=False, markup=False, soft_wrap=True)
        if not self.live:
            sys.stderr.flush()
