"""The recorder's model metadata (:func:`~rdlmpc.launch.recorder.model_metadata`) kept on disk beside the
compiled problems (:func:`~rdlmpc.protocol.cachedir.cache_dir`), so that a recorder starting on a system it
has seen before reads it instead of computing it.

Computing it is most of a recorder's start-up on a continuous-time system: every vertex discretised, the
hull error sampled by NNLS, and scipy's ``linalg`` and ``optimize`` imported for it (docs/performance.md,
"Problem cache"). It is a pure function of the system, ``Ts`` and the code that computes it, so an entry is
addressed by all three: the system as the metadata writes it, ``repr(Ts)``, the source of every module of
``rdlmpc.plant`` and of the recorder, and the numpy and scipy versions. An entry is the strings the
recording gets, so a found one is the computed one to the bit. Written atomically; an unreadable or
foreign entry is computed again and replaced, never trusted; a cache that cannot be written only loses
the reuse.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..protocol.cachedir import cache_dir

log = logging.getLogger("rdlmpc")

#: The modules whose source the metadata depends on (a package: every module in it).
SOURCES = ("rdlmpc.plant", "rdlmpc.launch.recorder")
#: The distributions whose version the metadata depends on.
DISTRIBUTIONS = ("numpy", "scipy")


@functools.cache
def _code_digest() -> str:
    h = hashlib.sha256()
    for name in SOURCES:
        spec = importlib.util.find_spec(name)
        origin = Path(spec.origin) if spec is not None and spec.origin else None
        files = sorted(origin.parent.glob("*.py")) if origin is not None and origin.name == "__init__.py" else [origin]
        for path in files:
            h.update(f"{name}:{path.name if path else None}\0".encode())
            h.update(path.read_bytes() if path is not None else b"unknown")
    for dist in DISTRIBUTIONS:
        try:
            h.update(f"{dist}={importlib.metadata.version(dist)}\0".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{dist}=none\0".encode())
    return h.hexdigest()


def model_key(system_json: str, Ts: float) -> str:
    """The content address of the metadata of the system written as ``system_json`` at sample time ``Ts``."""
    blob = json.dumps({"system": system_json, "Ts": repr(Ts), "code": _code_digest()}).encode()
    return f"model-{hashlib.sha256(blob).hexdigest()[:24]}"


def cached_model_metadata(
    system: Any, Ts: float, compute: Callable[[Any, float], dict[str, str]], directory: Path | None = None
) -> dict[str, str]:
    """``compute(system, Ts)``, read from ``directory`` (default :func:`~rdlmpc.protocol.cachedir.cache_dir`;
    ``None`` there: no disk cache) when an earlier call stored it, else computed and stored."""
    directory = directory if directory is not None else cache_dir()
    if directory is None:
        return compute(system, Ts)
    system_json = json.dumps(system.to_dict())
    path = directory / f"{model_key(system_json, Ts)}.json"
    if path.exists():
        try:
            found = json.loads(path.read_text())
            if not (isinstance(found, dict) and all(isinstance(v, str) for v in found.values())):
                raise ValueError("not a table of strings")
            if found.get("system") != system_json or found.get("Ts") != repr(Ts):
                raise ValueError("holds another system")
            return found
        except (OSError, ValueError) as exc:  # corrupt, truncated, foreign: computed again, never trusted
            log.warning("model metadata %s unreadable (%s); computing it again", path, exc)
    meta = compute(system, Ts)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(meta))
        os.replace(tmp, path)  # atomic: a reader sees no entry or the whole one
    except OSError as exc:  # read-only home, full disk: the run goes on with what it computed
        log.warning("cannot store model metadata %s (%s)", path, exc)
    return meta


__all__ = ["cached_model_metadata", "model_key"]
