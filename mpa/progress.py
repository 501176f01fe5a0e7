"""Progress of long commands: a bar in a terminal, and where stderr is not a terminal (a log file,
CI, a pipe) one line every few seconds with what is done, the rate and the time left.

    with ProgressReport("episodes", total=120, unit="episodes") as progress:
        for ...:
            progress.advance()
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class ProgressReport:
    """``advance(n)`` after each unit of work; ``describe(text)`` renames the current phase;
    ``count(total, done)`` gives a phase its size and what was done before it.

    In a terminal (``interactive``, default: stderr is a TTY) a rich progress bar; otherwise a
    line on ``stream`` (default stderr) at most every ``every`` seconds and one at the end:
    ``label: done/total unit (rate unit/s, ETA m:ss)``."""

    def __init__(
        self,
        label: str,
        total: int | None = None,
        unit: str = "",
        every: float = 5.0,
        stream: TextIO | None = None,
        interactive: bool | None = None,
        transient: bool = False,
    ):
        self.label, self.total, self.unit, self.every = label, total, unit, every
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self.transient = transient
        self.done = self._base = 0
        self._counted = False
        self._bar = None
        self._task = None
        self._start = self._last = 0.0

    def __enter__(self) -> ProgressReport:
        self._start = self._last = time.monotonic()
        if self.interactive:
            from rich.console import Console
            from rich.progress import Progress

            self._bar = Progress(console=Console(file=self.stream), transient=self.transient)
            self._bar.__enter__()
            self._task = self._bar.add_task(self.label, total=self.total)
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
        elif exc[0] is None and (self.done or not self.total):  # a report of phases ends with its time too
            self._line(final=True)

    def advance(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.advance(self._task, n)
            return
        now = time.monotonic()
        if now - self._last >= self.every:
            self._last = now
            self._line()

    def count(self, total: int, done: int = 0) -> None:
        """The current phase has ``total`` units, ``done`` of them finished before it: the count
        starts there, and the rate and time left count only the units done from now on."""
        self.total, self.done, self._base, self._counted = total, done, done, True
        self._start = self._last = time.monotonic()
        if self._bar is not None:
            self._bar.update(self._task, total=total, completed=done)
        else:
            self._line()

    def describe(self, text: str) -> None:
        self.label = text
        if self._counted:  # the counted phase (``count``) is over: the new one has no count yet
            self.total, self.done, self._base, self._counted = None, 0, 0, False
            self._start = time.monotonic()
            if self._bar is not None:
                self._bar.update(self._task, total=None, completed=0)
        if self._bar is not None:
            self._bar.update(self._task, description=text)
        else:
            self._line()

    def _line(self, final: bool = False) -> None:
        elapsed = max(time.monotonic() - self._start, 1e-9)
        if not self.total and not self.done:  # a report of phases only (describe): no count to show
            state = f"done in {_clock(elapsed)}" if final else f"{_clock(elapsed)} so far"
            print(f"{self.label} ({state})", file=self.stream, flush=True)
            return
        rate = (self.done - self._base) / elapsed
        unit = f" {self.unit}" if self.unit else ""
        count = f"{self.done}/{self.total}" if self.total else f"{self.done}"
        parts = [f"{rate:.3g}{unit}/s"]
        if final:
            parts.append(f"done in {_clock(elapsed)}")
        elif self.total and rate > 0:
            parts.append(f"ETA {_clock((self.total - self.done) / rate)}")
        print(f"{self.label}: {count}{unit} ({', '.join(parts)})", file=self.stream, flush=True)
