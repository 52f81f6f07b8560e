"""A progress line that knows where it writes: a bar redrawn in place (``\\r``) with an ETA on a
terminal, and on a file or pipe a plain line every tenth of the way (no ``\\r`` frames in logs).

Not tqdm: with output redirected, tqdm either writes its ``\\r`` frames into the log or (with
``disable=None``) nothing at all, and a log of a long run should say how far it got.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

#: Bar width [characters] on a terminal.
BAR_WIDTH = 30
#: Redirected output: one line each time another ``1 / PLAIN_STEPS`` of the work is done.
PLAIN_STEPS = 10
#: Terminal: the bar is redrawn at most this often [s].
REDRAW_EVERY = 0.5


def format_eta(seconds: float) -> str:
    if not seconds == seconds or seconds == float("inf"):  # NaN: no rate yet
        return "--:--"
    seconds = int(round(max(seconds, 0.0)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``update(done, note)`` as work advances, ``close()`` at the end (prints the final state once).

    ``unit``: what is counted (``tick``, ``run``). ``tty``: force the terminal form or the plain
    one (default: ``stream.isatty()``). ``clock``: seconds, monotonic (a test passes its own).
    """

    def __init__(self, total: int, unit: str = "tick", *, stream: TextIO | None = None, tty: bool | None = None,
                 enabled: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.total = max(int(total), 1)
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        try:
            self.tty = bool(self.stream.isatty()) if tty is None else tty
        except (AttributeError, ValueError):  # a closed or odd stream: plain lines
            self.tty = False
        self._clock = clock
        self._t0: float | None = None
        self._done0 = 0
        self._last_draw = float("-inf")
        self._last_step = -1
        self._done = 0
        self._note = ""
        self._closed = False

    def eta(self, done: int) -> float:
        """Seconds left at the mean rate since the first update; NaN before any progress."""
        if self._t0 is None or done <= self._done0:
            return float("nan")
        rate = (done - self._done0) / max(self._clock() - self._t0, 1e-9)
        return (self.total - done) / rate

    def line(self, done: int, note: str = "") -> str:
        done = min(max(done, 0), self.total)
        pct = 100.0 * done / self.total
        text = f"{self.unit} {done}/{self.total} ({pct:3.0f} %)  ETA {format_eta(self.eta(done))}"
        if self.tty:
            filled = int(BAR_WIDTH * done / self.total)
            text = f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {text}"
        return f"{text}  {note}" if note else text

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled or self._closed:
            return
        now = self._clock()
        if self._t0 is None:
            self._t0, self._done0 = now, done
        self._done, self._note = done, note
        if self.tty:
            if now - self._last_draw >= REDRAW_EVERY or done >= self.total:
                self._last_draw = now
                self.stream.write("\r" + self.line(done, note) + "\033[K")
                self.stream.flush()
            return
        step = PLAIN_STEPS * min(done, self.total) // self.total
        if step > self._last_step:
            self._last_step = step
            self.stream.write(self.line(done, note) + "\n")
            self.stream.flush()

    def close(self) -> None:
        """The last state, then a newline on a terminal; nothing more in a log if it already said it."""
        if not self.enabled or self._closed:
            return
        if self._t0 is not None:
            if self.tty:
                self.stream.write("\r" + self.line(self._done, self._note) + "\033[K\n")
            elif self._done < self.total:  # stopped short: say where (a complete run said so at 100 %)
                self.stream.write(self.line(self._done, self._note) + "\n")
            self.stream.flush()
        self._closed = True


__all__ = ["Progress", "format_eta"]
