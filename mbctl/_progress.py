"""Progress on stderr, for the command line: rich's progress bar on a terminal, plain
lines otherwise (a log, CI, a pipe).

rich (which typer brings) is imported only when stderr is a terminal: importing it costs
0.2-0.4 s here, which a scripted or benchmarked run does not pay.
"""

from __future__ import annotations

import sys


EVERY_S = 2.0  # off a terminal, a line at least this often while a bar is open [s]
IDLE_S = 30.0  # a bar not updated for this long stops its lines (a step takes at most 10 s)


class Bar:
    """One progress bar of ``total`` units of ``what``: ``update(done)``, then ``close()``.

    On a terminal, rich's bar (which redraws its clock by itself). Off a terminal, a line
    at least every EVERY_S seconds, from a small thread, however long one unit takes (a
    slow plugin's step), and with ``lines`` also one at every 10 %."""

    def __init__(self, label: str, total: int, what: str = "", *, lines: bool = True):
        self.label, self.total, self.what, self.lines = label, max(1, int(total)), what, lines
        self._next_line = 0
        self._rich = None
        self._done = 0
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self._rich = Progress(TextColumn("  {task.description}"), BarColumn(), MofNCompleteColumn(),
                                  TextColumn(what), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                                  console=Console(stderr=True), transient=True)
            self._rich.start()
            self._task = self._rich.add_task(label, total=self.total)
            return
        import threading
        import time

        self._clock = time.monotonic
        self._t0 = self._last = self._updated = self._clock()
        self._stream = sys.stderr  # the stream of this bar (a bar left open never writes elsewhere)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="mbctl-progress", daemon=True)
        self._thread.start()

    def _line(self, clock: bool = True) -> None:
        done = self._done
        pct = 100 * done // self.total
        elapsed = f", {self._clock() - self._t0:.0f} s" if clock else ""
        self._stream.write(f"  {self.label}: {pct:3d}% ({done}/{self.total}{' ' + self.what if self.what else ''}"
                           f"{elapsed})\n")
        self._stream.flush()
        self._last = self._clock()

    def _beat(self) -> None:
        while not self._stop.wait(0.1):
            with self._lock:
                now = self._clock()
                if now - self._updated > IDLE_S:  # left open (its loop ended by an error): quiet
                    self._stop.set()
                elif not self._stop.is_set() and now - self._last >= EVERY_S:
                    try:
                        self._line()
                    except (OSError, ValueError):  # the stream was closed
                        self._stop.set()

    def update(self, done: int) -> None:
        if self._rich is not None:
            self._rich.update(self._task, completed=done)
            return
        with self._lock:
            self._done = done
            self._updated = self._clock()
            if self.lines and (done >= self._next_line or done >= self.total):
                self._line(clock=False)
                self._next_line = done + max(1, self.total // 10)
            elif self._clock() - self._last >= EVERY_S:
                self._line()

    def close(self) -> None:
        if self._rich is not None:
            self._rich.stop()
            self._rich = None
        elif getattr(self, "_stop", None) is not None and not self._stop.is_set():
            with self._lock:
                self._stop.set()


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
