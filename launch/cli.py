"""The ``rdlmpc`` command: ``run`` (the main job), each node alone, ``replay``, ``simulate`` and ``config``.

Bad input never ends in a traceback: every path and option is checked before any node starts,
and each error is one line on stderr naming what is wrong, with exit code :data:`EXIT_USAGE`
(2: the command line, a config or an input file is wrong) or :data:`EXIT_FAILED` (1: the run
itself failed, e.g. a router could not be reached). A run that completed but failed its control
(``run``, ``simulate``, ``replay``, ``compare``) ends with a line naming the failures and exits 4
(an applied input not certified), 5 (the true state outside the certified set beyond its
confidence) or 6 (the loop diverged), the largest when several (launch/outcome.py). ``--preset`` and
``--config`` are refused together: a config file is complete on its own (every key it leaves out takes
the default, which is the ``paper`` preset), so layering it over another preset would make one file
mean different runs; ``rdlmpc config show --preset P --toml`` prints a preset as a file to start from.

The options are declared in :mod:`~rdlmpc.launch.parser`, checked in :mod:`~rdlmpc.launch.inputs`,
and carried out in :mod:`~rdlmpc.launch.commands` and :mod:`~rdlmpc.launch.node_cmd`; this module is
the entry point (``rdlmpc``, ``python -m rdlmpc.launch.cli``) and turns every error into its line.
"""

from __future__ import annotations

import argparse
import os
import sys

from ..plant.validate import ConfigError
from .closedpipe import quiet_exit, stdout_closed
from .commands import COMMANDS
from .inputs import EXIT_FAILED, EXIT_HOSTS_MISSING, EXIT_USAGE, HostsMissing, RunFailed, one_line
from .node_cmd import node_command
from .parser import parser

#: Set to anything to get the traceback of an unexpected error instead of its one line.
DEBUG_ENV = "RDLMPC_DEBUG"
#: The exit code of a command ended by Ctrl-C (the shell's 128 + SIGINT).
EXIT_INTERRUPTED = 130


def main(argv: list[str] | None = None) -> int:
    """The command's exit code; a closed standard output ends it quietly (:mod:`~rdlmpc.launch.closedpipe`)."""
    try:
        code = _main(argv)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's last flush
        return code
    except BrokenPipeError as exc:
        return quiet_exit() if stdout_closed() else _error(exc, EXIT_FAILED)


def _main(argv: list[str] | None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error, already printed as one line
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return dispatch(args)
    except ConfigError as exc:
        return _error(exc, EXIT_USAGE)
    except HostsMissing as exc:  # before RunFailed, which it is: nothing started, a code of its own
        return _error(exc, EXIT_HOSTS_MISSING)
    except RunFailed as exc:
        return _error(exc, EXIT_FAILED)
    except FileNotFoundError as exc:
        return _error(f"no such file: {exc.filename}", EXIT_USAGE)
    except BrokenPipeError as exc:
        if stdout_closed():
            raise  # main's: quiet
        return _error(exc, EXIT_FAILED)
    except OSError as exc:  # a file that vanished or filled the disk mid-run
        return _error(f"{exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}", EXIT_FAILED)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Exception as exc:
        if type(exc).__name__ == "ZError":  # a refused or unreachable router
            return _error(f"zenoh: {exc}", EXIT_FAILED)
        if os.environ.get(DEBUG_ENV):
            raise
        return _error(f"unexpected {type(exc).__name__}: {exc} (set {DEBUG_ENV}=1 for the traceback)", EXIT_FAILED)
    except BaseException as exc:
        # A Rust panic inside Zenoh surfaces as pyo3's PanicException, a BaseException.
        if type(exc).__name__ != "PanicException" or os.environ.get(DEBUG_ENV):
            raise
        return _error(f"zenoh panicked: {exc}", EXIT_FAILED)


def _error(exc: BaseException | str, code: int) -> int:
    print(f"rdlmpc: error: {one_line(str(exc))}", file=sys.stderr)
    return code


def dispatch(args: argparse.Namespace) -> int:
    """Run the command ``args.cmd``; anything else is one of the nodes."""
    return COMMANDS.get(args.cmd, node_command)(args)


if __name__ == "__main__":
    sys.exit(main())
