"""Where a recording comes from: the command line, the git commit of the code, the host and its CPU.

The launcher computes it once (:func:`provenance`) and hands it to the recorder in its environment
(:data:`PROVENANCE_ENV`), since the command line is the launcher's; a recorder started by hand
describes itself. The recorder writes it as the ``rdlmpc.provenance`` metadata record. Nothing
here may fail a run: every probe that cannot answer says ``unknown``.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

#: Environment variable that carries the launcher's provenance (JSON) to the recorder.
PROVENANCE_ENV = "RDLMPC_PROVENANCE"
#: Longest a git probe may take [s]: a slow network file system must not delay a run.
GIT_TIMEOUT = 2.0
UNKNOWN = "unknown"


def git_commit(source: Path | None = None) -> str:
    """The commit of the checkout this code runs from, ``+dirty`` when tracked files changed; ``unknown``
    when it is not a checkout of rdlmpc (an installed wheel), or git is missing or slow."""
    here = source or Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(here), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT,
            check=True,
            stdin=subprocess.DEVNULL,
        ).stdout.strip()

    try:
        top = Path(git("rev-parse", "--show-toplevel"))
        # only our own checkout: a wheel installed in a venv inside some other repository is not it
        if 'name = "rdlmpc"' not in (top / "pyproject.toml").read_text():
            return UNKNOWN
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError, ValueError):
        return UNKNOWN
    return commit + ("+dirty" if dirty else "")


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; elsewhere what :mod:`platform` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or UNKNOWN


def provenance(argv: list[str] | None = None) -> dict[str, str]:
    """The record, as strings (MCAP metadata is a string map)."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 0
    return {
        "command": shlex.join(sys.argv if argv is None else argv),
        "cwd": os.getcwd(),
        "git_commit": git_commit(),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": str(os.cpu_count() or 0),
        "cpu_usable": str(usable),
        "python": platform.python_version(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def from_env() -> dict[str, str]:
    """The launcher's record from :data:`PROVENANCE_ENV`, or this process's own."""
    text = os.environ.get(PROVENANCE_ENV)
    if text:
        try:
            data = json.loads(text)
            if isinstance(data, dict):
                return {str(k): str(v) for k, v in data.items()}
        except ValueError:
            pass
    return provenance()


__all__ = ["PROVENANCE_ENV", "cpu_model", "from_env", "git_commit", "provenance"]
