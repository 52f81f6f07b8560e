"""Rust's panic text kept off stderr while a solver runs (docs/reliability.md, "Solver panics").

Clarabel is Rust: a panic inside it (``Eigval error`` in the PSD cone's step length, on an infeasible
LMI with iterative refinement off) reaches Python as pyo3's ``PanicException``, which the solve path
turns into a failed solve (``agents/compiled.py``), but Rust's panic hook has already written its
message, and with ``RUST_BACKTRACE`` set a whole backtrace, straight to file descriptor 2. No Python
API replaces that hook, so :class:`StderrGuard` points descriptor 2 at a temporary file while a solve
runs (a ``dup``, two ``dup2``, a ``close`` and an ``fstat``: microseconds) and afterwards copies back to the real stderr
everything but the panic text; the caller reports each panic in one line through its logger.

One guard per process (:func:`process_guard`); threads share it (a depth count: the first in
redirects, the last out restores and drains), so several agents hosted in one process are covered.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading

#: The first line of Rust's panic message: ``thread '<name>' panicked at <file>:<line>:<col>:``.
_PANIC_HEAD = re.compile(r"^thread '.*' panicked at ")
#: The lines of Rust's panic output after its message: the backtrace note, the frames, their sources.
_PANIC_TAIL = re.compile(r"^(note: .*RUST_BACKTRACE.*|stack backtrace:|\s+\d+: .*|\s+at .*)$")


def strip_panics(text: str) -> tuple[str, list[str]]:
    """``(text without Rust's panic output, each panic's message)``: the message is the line after the
    ``thread '...' panicked at <source>`` line (that line, the blank line Rust puts before it and the
    backtrace go; the source location is Clarabel's, of no use to a user)."""
    lines = text.split("\n")
    kept: list[str] = []
    messages: list[str] = []
    i = 0
    while i < len(lines):
        if _PANIC_HEAD.match(lines[i]):
            if kept and kept[-1] == "":
                kept.pop()
            i += 1
            msg = []
            while i < len(lines) and lines[i] and not _PANIC_TAIL.match(lines[i]) and not _PANIC_HEAD.match(lines[i]):
                msg.append(lines[i])
                i += 1
            while i < len(lines) and _PANIC_TAIL.match(lines[i]):
                i += 1
            messages.append(" ".join(msg) or "(no message)")
            continue
        kept.append(lines[i])
        i += 1
    return "\n".join(kept), messages


class StderrGuard:
    """Context manager: descriptor 2 into a temporary file for the duration, then back, the capture copied
    to the real stderr without panic text. :attr:`panics` counts the panics it swallowed, :attr:`messages`
    keeps their messages (the first few). Inactive (a no-op) if descriptor 2 cannot be duplicated."""

    #: panic messages kept (the count goes on)
    KEEP = 10

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._file = None
        self._real = -1
        self.panics = 0
        self.messages: list[str] = []
        try:
            self._file = tempfile.TemporaryFile()
        except OSError:
            self._file = None

    def __enter__(self) -> "StderrGuard":
        if self._file is None:
            return self
        with self._lock:
            if self._depth == 0:
                try:  # whatever descriptor 2 is now (a test's capture may change it between calls)
                    self._real = os.dup(2)
                except OSError:
                    return self  # no stderr to keep clean
                os.dup2(self._file.fileno(), 2)
            self._depth += 1
        return self

    def __exit__(self, *exc) -> None:
        if self._file is None:
            return
        with self._lock:
            if self._depth == 0:
                return  # entered without a descriptor 2
            self._depth -= 1
            if self._depth == 0:
                os.dup2(self._real, 2)
                os.close(self._real)
                self._drain()

    def _drain(self) -> None:
        fd = self._file.fileno()
        size = os.fstat(fd).st_size
        if not size:
            return
        os.lseek(fd, 0, os.SEEK_SET)
        data = b""
        while len(data) < size:
            chunk = os.read(fd, size - len(data))
            if not chunk:
                break
            data += chunk
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        text, messages = strip_panics(data.decode("utf-8", "replace"))
        self.panics += len(messages)
        self.messages.extend(messages[: max(0, self.KEEP - len(self.messages))])
        if text.strip():
            os.write(2, text.encode())

    def __call__(self) -> "StderrGuard":
        """The guard as a context-manager factory (what ``agents.compiled.set_solver_hooks`` takes)."""
        return self


_PROCESS_GUARD: StderrGuard | None = None


def process_guard() -> StderrGuard:
    """This process's one :class:`StderrGuard` (made at the first call)."""
    global _PROCESS_GUARD
    if _PROCESS_GUARD is None:
        _PROCESS_GUARD = StderrGuard()
    return _PROCESS_GUARD


__all__ = ["StderrGuard", "process_guard", "strip_panics"]
