"""Progress on stderr, for the command line: rich's progress bar on a terminal, plain
lines otherwise (a log, CI, a pipe).

rich (which typer brings) is imported only when stderr is a terminal: importing it costs
0.2-0.4 s here, which a scripted or benchmarked run does not pay.
"""

from __future__ import annotations

import sys


class Bar:
    """One progress bar of ``total`` units of ``what``: ``update(done)``, then ``close()``.

    lines: off a terminal, print a line at every 10 % (else print nothing there)."""

    def __init__(self, label: str, total: int, what: str = "", *, lines: bool = True):
        self.label, self.total, self.what, self.lines = label, max(1, int(total)), what, lines
        self._next_line = 0
        self._rich = None
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self._rich = Progress(TextColumn("  {task.description}"), BarColumn(), MofNCompleteColumn(),
                                  TextColumn(what), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                                  console=Console(stderr=True), transient=True)
            self._rich.start()
            self._task = self._rich.add_task(label, total=self.total)

    def update(self, done: int) -> None:
        if self._rich is not None:
            self._rich.update(self._task, completed=done)
        elif self.lines and (done >= self._next_line or done >= self.total):
            pct = 100 * done // self.total
            sys.stderr.write(f"  {self.label}: {pct:3d}% ({done}/{self.total}{' ' + self.what if self.what else ''})\n")
            sys.stderr.flush()
            self._next_line = done + max(1, self.total // 10)

    def close(self) -> None:
        if self._rich is not None:
            self._rich.stop()
            self._rich = None


def counter(what: str):
    """``update(done, total)`` for a loop whose total is known at the first call (sweeps,
    tune): a Bar opened then and closed when done reaches total."""
    state: dict = {}

    def update(done: int, total: int) -> None:
        bar = state.get("bar")
        if bar is None:
            bar = state["bar"] = Bar(what, total)
        bar.update(done)
        if done >= total:
            bar.close()
            state.pop("bar", None)

    return update
