"""Where this machine's caches live (:func:`cache_dir`): the compiled problems
(:mod:`~rdlmpc.protocol.problemcache`) and the recorder's model metadata (:mod:`~rdlmpc.launch.modelcache`).

A module of its own, importing nothing of the maths: a process that only needs the path (the recorder)
does not import the solvers with it.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "RDLMPC_CACHE"


def cache_dir() -> Path | None:
    """``$RDLMPC_CACHE`` if set (``off``, ``0``, ``none`` or empty: no disk cache, ``None``), else
    ``$XDG_CACHE_HOME/rdlmpc/problems`` or ``~/.cache/rdlmpc/problems``."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rdlmpc" / "problems"


__all__ = ["CACHE_ENV", "cache_dir"]
