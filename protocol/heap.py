"""A node's heap before its ticks start, kept out of the cyclic garbage collector's full passes.

A node builds almost everything it will hold before its first tick: imports, compiled problems, its
agents and their warm-up. Python's collector sees all of it again in every full (generation 2) pass;
in a host of 16 agents such a pass stops every agent of the process at once, and in a real-time run
the inputs of that tick come late together. :func:`settle` collects once and freezes what survives
(:func:`gc.freeze`): the collector still runs, on what is made during the run only.
``RDLMPC_GC_FREEZE=0`` turns it off (to measure what it saves).
"""

from __future__ import annotations

import gc
import os

#: ``0``/``off``/``false``/``no`` in a node's environment: no freeze (benchmarks compare both).
FREEZE_ENV = "RDLMPC_GC_FREEZE"


def settle() -> bool:
    """Collect, then freeze the surviving objects; returns whether it froze (:data:`FREEZE_ENV`)."""
    if os.environ.get(FREEZE_ENV, "").strip().lower() in ("0", "off", "false", "no"):
        return False
    gc.collect()
    gc.freeze()
    return True


__all__ = ["FREEZE_ENV", "settle"]
