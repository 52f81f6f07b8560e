"""SIGINT/SIGTERM as a flag, for every process of a run: the launcher, the router command and each node.

The first signal sets the flag and the process's loop ends in its own time (a node closes its
session, the recorder finishes its file); a second one gets out of a stuck loop. Here, in the
protocol layer, because the nodes use it as much as the launcher does (``launch/`` is imported by
nothing).
"""

from __future__ import annotations

import signal
import socket
import threading
from collections.abc import Iterable
from types import FrameType
from typing import Any

__all__ = ["ShutdownFlag", "ShutdownRequested", "shutdown_signals", "signal_name"]


def signal_name(num: int) -> str:
    """``"SIGTERM"`` for 15; ``"signal 99"`` for a number that names no signal."""
    try:
        return signal.Signals(num).name
    except ValueError:
        return f"signal {num}"


#: Bytes the shutdown watcher reads at once from the signal wakeup socket (one per signal).
_WAKEUP_READ = 64


class ShutdownRequested(Exception):
    """Raised by :class:`ShutdownFlag` on a repeated signal (or by :meth:`ShutdownFlag.check`)."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(f"shutdown requested by {signal_name(signum)}")


class ShutdownFlag:
    """SIGINT/SIGTERM handlers that set a flag instead of killing the launcher.

    The first signal sets the flag (:meth:`is_set`, :meth:`wait`, :attr:`signum`); the
    caller's loop notices it and shuts down. A second signal while the flag is set
    raises :class:`ShutdownRequested` in the main thread (an impatient second Ctrl-C
    still gets out of a stuck loop; the supervisor's context manager still reaps the
    children). Previous handlers are restored on exit. Must be entered in the main
    thread.

    The handler takes no lock: ``threading.Event.set()``'s lock is not reentrant, so a signal
    landing while the main thread held it (inside ``set()`` for an earlier signal, or inside
    ``wait()``) would block the handler on its own thread for ever (a recorder whose launcher is
    SIGKILLed gets two SIGTERMs a second apart: the parent-death signal, then its own on losing the
    router). The handler only stores the signal; the C-level handler also writes its number to a
    socket (:func:`signal.set_wakeup_fd`), and a watcher thread, not the interrupted one, sets the
    event that :meth:`wait` blocks on, so a wait still ends as soon as the signal comes.
    """

    def __init__(
        self,
        signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
        *,
        raise_on_repeat: bool = True,
    ) -> None:
        self._signals = tuple(signals)
        self._raise_on_repeat = raise_on_repeat
        self._event = threading.Event()
        self._requested = False  # written by the handler: a plain store, no lock
        self._previous: dict[int, Any] = {}
        self._previous_fd = -1
        self._wakeup: tuple[socket.socket, socket.socket] | None = None
        self.signum: int | None = None

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self._requested and self._raise_on_repeat:
            raise ShutdownRequested(signum)
        self.signum = signum
        self._requested = True

    def _watch(self, sock: socket.socket) -> None:
        """Set the event for each of our signals the C-level handler wrote (a thread of its own)."""
        while True:
            try:
                data = sock.recv(_WAKEUP_READ)
            except OSError:
                return  # closed by restore()
            if not data:
                return
            if any(b in self._signals for b in data):
                self._event.set()

    def install(self) -> ShutdownFlag:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("signal handlers can only be installed from the main thread")
        reader, writer = socket.socketpair()
        writer.setblocking(False)  # the C-level handler must never block on a full buffer
        self._wakeup = (reader, writer)
        self._previous_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
        threading.Thread(target=self._watch, args=(reader,), name="shutdown-signals", daemon=True).start()
        for sig in self._signals:
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def restore(self) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
        self._previous.clear()
        if self._wakeup is not None:
            signal.set_wakeup_fd(self._previous_fd)
            for sock in self._wakeup:
                try:
                    sock.shutdown(socket.SHUT_RDWR)  # ends the watcher's recv
                except OSError:
                    pass
                sock.close()
            self._wakeup = None

    def is_set(self) -> bool:
        return self._requested or self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._requested or self._event.wait(timeout)

    def set(self, signum: int = signal.SIGTERM) -> None:
        """Request shutdown programmatically (e.g. a required process died); never from a signal handler."""
        self.signum = signum
        self._requested = True
        self._event.set()

    def check(self) -> None:
        """Raise :class:`ShutdownRequested` if the flag is set."""
        if self.is_set():
            raise ShutdownRequested(self.signum or signal.SIGTERM)

    def __enter__(self) -> ShutdownFlag:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()


def shutdown_signals(
    signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM), *, raise_on_repeat: bool = True
) -> ShutdownFlag:
    """``with shutdown_signals() as flag:`` -- see :class:`ShutdownFlag`."""
    return ShutdownFlag(signals, raise_on_repeat=raise_on_repeat)
