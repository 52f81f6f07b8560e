"""A progress line that knows where it writes: a bar redrawn in place (``\\r``) with an ETA on a
terminal, and on a file or pipe a plain line every tenth of the way (no ``\\r`` frames in logs).
And :class:`CompileNotice`: the one line before the first run of a new system compiles its problems.

Not tqdm: with output redirected, tqdm either writes its ``\\r`` frames into the log or (with
``disable=None``) nothing at all, and a log of a long run should say how far it got.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Callable, TextIO

from ..protocol.problemcache import DiskProblemCache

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

    def __init__(
        self,
        total: int,
        unit: str = "tick",
        *,
        stream: TextIO | None = None,
        tty: bool | None = None,
        enabled: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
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


#: Beside the compiled problems: how long the last compile on this machine took, for the next notice.
COMPILE_TIMES = "compile-seconds.json"


class CompileNotice(DiskProblemCache):
    """The launcher's problem cache, which says in one line, before its first compile, what the wait is
    (the first run of a system on this machine compiles its optimisation problems, which takes seconds
    a problem) and, from the last compile here, how long that took; and then remembers this compile's
    problems and seconds (:data:`COMPILE_TIMES` in the cache directory)."""

    def __init__(self, directory: Path | None, what: str, say: Callable[[str], None]) -> None:
        super().__init__(directory)
        self.what, self.say = what, say
        self.seconds = 0.0  #: spent compiling [s]
        self._miss: float | None = None

    def _times(self) -> Path | None:
        return None if self.directory is None else self.directory / COMPILE_TIMES

    def last_compile(self) -> tuple[int, float] | None:
        """``(problems, seconds)`` of the last compile on this machine (wall time, [s]); None if unknown."""
        try:
            d = json.loads(self._times().read_text())  # type: ignore[union-attr]
            return int(d["problems"]), float(d["seconds"])
        except (AttributeError, OSError, ValueError, KeyError, TypeError):
            return None

    def line(self) -> str:
        where = f"; then cached in {self.directory}" if self.directory is not None else " (the disk cache is off)"
        last = self.last_compile()
        how_long = (
            f"; the last compile here took {last[1]:.0f} s for {last[0]} problem(s), about "
            f"{last[1] / max(last[0], 1):.0f} s each"
            if last is not None
            else ""
        )
        return (
            f"compiling the optimisation problems of {self.what} (its first run on this machine{where}){how_long} ..."
        )

    def load(self, key: str):
        found = super().load(key)
        if found is None:  # ProblemCache.get compiles it now, then stores it
            if self._miss is None and self.compiled == 0:
                self.say(self.line())
            self._miss = time.perf_counter()
        return found

    def store(self, key: str, problem) -> None:
        if self._miss is not None:
            self.seconds += time.perf_counter() - self._miss
            self._miss = None
        super().store(key, problem)
        path = self._times()
        if path is not None and self.compiled:
            try:
                path.write_text(json.dumps({"problems": self.compiled, "seconds": self.seconds}))
            except OSError:
                pass  # a read-only cache only loses the estimate (the problem itself is reported by store)


__all__ = ["COMPILE_TIMES", "CompileNotice", "Progress", "format_eta"]
