"""Progress reporting for the pipeline's stages.

A rich progress bar on a terminal, one plain line per stage (start and end) when output is
not a TTY, nothing with ``quiet``. Library code takes a ``Progress`` and calls
``with progress.stage("ICP", total=n) as advance: advance(k)``.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Callable, Iterator

Advance = Callable[[int], None]


class Progress:
    """Silent progress: the base class, and what ``quiet`` gives."""

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Advance]:
        yield lambda n=1: None


class PlainProgress(Progress):
    """One line when a stage starts and one when it ends (for logs and CI)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Advance]:
        count = [0]
        t0 = time.perf_counter()
        suffix = f" ({total})" if total else ""
        print(f"{name}{suffix} ...", file=self.stream, flush=True)

        def advance(n: int = 1) -> None:
            count[0] += n

        yield advance
        print(f"{name}: done in {time.perf_counter() - t0:.2f} s", file=self.stream, flush=True)


class RichProgress(Progress):
    """A rich progress bar per stage."""

    def __init__(self, console=None):
        from rich.console import Console

        self.console = console or Console(stderr=True)

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Advance]:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichBar, TextColumn, TimeElapsedColumn

        columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
        with RichBar(*columns, console=self.console, transient=False) as bar:
            task = bar.add_task(name, total=total)

            def advance(n: int = 1) -> None:
                bar.advance(task, n)

            yield advance
            if total:
                bar.update(task, completed=total)


def make_progress(quiet: bool = False) -> Progress:
    if quiet:
        return Progress()
    if sys.stderr.isatty():
        return RichProgress()
    return PlainProgress()


def terminal_progress(show: bool) -> Progress:
    """A rich bar when ``show`` (a terminal), otherwise silent: for commands whose stderr must stay one error line."""
    return RichProgress() if show else Progress()
