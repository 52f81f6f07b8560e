"""A closed standard output ends a command quietly: ``rdlmpc config show | head -1``, ``... | true``.

Python ignores SIGPIPE, so a write to a pipe whose reader has gone raises BrokenPipeError, which
the CLI's last resort used to print as ``rdlmpc: error: Broken pipe``. What Python's documentation
recommends for a command line tool (``signal`` module, "Note on SIGPIPE") is done instead: standard
output is pointed at ``/dev/null``, so that the interpreter's last flush at exit cannot fail again,
and the command exits 1 with nothing on stderr. Only a closed *standard output* is taken so: a broken
pipe anywhere else (a socket, a child) is still an error.
"""

from __future__ import annotations

import os
import select
import sys

#: The exit code of a command whose standard output was closed (the documentation's recipe).
EXIT_CLOSED_PIPE = 1


def stdout_closed() -> bool:
    """Standard output is a pipe (or socket) whose reading end has gone."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    poll = select.poll()
    poll.register(fd, select.POLLOUT)
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))


def quiet_exit() -> int:
    """Standard output onto ``/dev/null`` (nothing more can fail on it); :data:`EXIT_CLOSED_PIPE`."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)
    return EXIT_CLOSED_PIPE


__all__ = ["EXIT_CLOSED_PIPE", "quiet_exit", "stdout_closed"]
