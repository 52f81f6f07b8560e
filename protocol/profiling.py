"""Benchmarks only: a cProfile of a node's main thread, asked for by the environment.

``RDLMPC_PROFILE=<dir>`` profiles every agent and the plant that the launcher starts (``run_agent``, a host's
agents and ``run_plant`` call :func:`profiled`); ``<dir>:<node>,<node>`` only the nodes named (``agent-1``, ``plant``).
Each writes ``<dir>/<node>.prof`` when it returns (read it with :mod:`pstats`). The clock is the thread's CPU time,
so time spent waiting for
messages is not counted; the Zenoh threads' callbacks are not profiled (their CPU is in
``benchmarks/runtime.py --cpu``). cProfile slows what it measures several times over: read shares.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

#: the environment variable: ``<dir>`` or ``<dir>:<node>,<node>,...``
PROFILE_ENV = "RDLMPC_PROFILE"


def profile_target(node: str, spec: str | None) -> str | None:
    """Where ``node`` writes its profile under ``spec`` (the variable's value), or None: not profiled."""
    if not spec:
        return None
    directory, sep, names = spec.rpartition(":") if ":" in spec else (spec, "", "")
    if sep and node not in {n.strip() for n in names.split(",")}:
        return None
    return os.path.join(directory, f"{node}.prof")


def profiled(node: str, fn: Callable[[], Any]) -> Any:
    """``fn()``, under cProfile when :data:`PROFILE_ENV` asks for ``node``."""
    target = profile_target(node, os.environ.get(PROFILE_ENV))
    if target is None:
        return fn()
    import cProfile  # only when asked for

    prof = cProfile.Profile(time.thread_time)
    try:
        return prof.runcall(fn)
    finally:
        prof.dump_stats(target)
