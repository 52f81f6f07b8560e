"""Compiled optimisation problems on disk, shared by every process of a machine.

An agent that finds its LMI and QP here (:class:`~rdlmpc.agents.compiled.CompiledProblem`,
content-addressed by :func:`~rdlmpc.agents.compiled.problem_key`) never imports cvxpy: it
starts faster and with less memory (docs/performance.md, "Problem cache"). The launcher fills the cache before
it spawns the agents (:func:`precompile`: three problems for any chain of three links or
more), so N agents do not compile the same three problems N times on a 2-core machine.

The directory is ``$RDLMPC_CACHE`` if set (``off`` disables the disk, each process then
compiles in memory), else ``$XDG_CACHE_HOME/rdlmpc/problems`` or
``~/.cache/rdlmpc/problems``. Files are written atomically; an unreadable or corrupt file is
reported and compiled again, never trusted and never fatal. A key covers the builder's and
the compiler's source and the cvxpy and Clarabel versions, so an entry cannot go stale.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

from ..agents.build import link_agent
from ..agents.compiled import CompiledProblem, ProblemCache
from ..agents.methods import DISTRIBUTED
from ..agents.replug import change_designs
from ..plant.discrete import discretise
from .config import RunConfig

log = logging.getLogger(__name__)

CACHE_ENV = "RDLMPC_CACHE"


def cache_dir() -> Path | None:
    """Where compiled problems live (module docstring); ``None`` when the disk cache is off."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rdlmpc" / "problems"


class DiskProblemCache(ProblemCache):
    """:class:`~rdlmpc.agents.compiled.ProblemCache` persisted as ``<directory>/<key>.npz``."""

    def __init__(self, directory: Path | None) -> None:
        super().__init__()
        self.directory = directory
        self.loaded = 0  #: problems read from disk
        self.errors: list[str] = []  #: what went wrong reading or writing (each also logged)
        self._unreadable: set[tuple[str, int, int]] = set()  # (key, mtime, size) of files found unreadable

    def _path(self, key: str) -> Path | None:
        return None if self.directory is None else self.directory / f"{key}.npz"

    def load(self, key: str) -> CompiledProblem | None:
        path = self._path(key)
        if path is None or not path.exists():
            return None
        try:
            seen = path.stat()
            if (key, seen.st_mtime_ns, seen.st_size) in self._unreadable:
                return None  # the same file this cache found unreadable: reported once
            problem = CompiledProblem.from_bytes(path.read_bytes())
            if problem.key != key:
                raise ValueError(f"holds {problem.key!r}")
        except Exception as exc:  # corrupt, truncated, foreign: compile again, never trust it
            try:
                seen = path.stat()
                self._unreadable.add((key, seen.st_mtime_ns, seen.st_size))
            except OSError:
                pass
            self.errors.append(f"{path}: {exc}")
            log.warning("compiled problem %s unreadable (%s); compiling it again", path, exc)
            return None
        self.loaded += 1
        return problem

    @contextlib.contextmanager
    def exclusive(self, key: str) -> Iterator[None]:
        """An advisory lock on ``<directory>/.<key>.lock`` while ``key`` is compiled: processes that
        start together (agents of one shape, test workers) wait for one compile instead of each
        compiling. The kernel releases it if the holder dies; a directory that cannot hold the lock
        file only loses the sharing."""
        path = self._path(key)
        try:
            if path is None:
                raise OSError("no disk cache")
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path.with_name(f".{key}.lock"), os.O_RDWR | os.O_CREAT, 0o600)
        except OSError:
            yield
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the lock

    def store(self, key: str, problem: CompiledProblem) -> None:
        path = self._path(key)
        if path is None:
            return
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(problem.to_bytes())
            os.replace(tmp, path)  # atomic: a reader sees the old file or the new one, never half
        except OSError as exc:  # read-only home, full disk: the problem still works from memory
            self.errors.append(f"{path}: {exc}")
            log.warning("cannot store compiled problem %s (%s); continuing without the disk cache", path, exc)


def precompile(cfg: RunConfig, cache: ProblemCache) -> tuple[int, float]:
    """Compile (or find) every problem the agents of ``cfg`` need; ``(compiled, seconds)``.

    Builds each link's controller once against ``cache``; agents of the same shape share a
    problem, so this compiles at most three (end link, middle link, QP) whatever N is.
    """
    if cfg.run.method not in DISTRIBUTED:
        return 0, 0.0
    t0 = time.perf_counter()
    before = cache.compiled
    dsys = discretise(cfg.system_spec, cfg.run.Ts)
    for i in range(cfg.n_agents):
        link_agent(cfg.run.method, dsys, i, cfg.noise, cfg.method_params, cache)
    if cfg.event or not all(a.present for a in cfg.system_spec.agents):
        # plug and play: the shapes the run's changes may make its agents design (agents/replug.py)
        for system, i in change_designs(cfg.system_spec, cfg.event, cfg.run.Ts):
            link_agent(cfg.run.method, discretise(system, cfg.run.Ts), i, cfg.noise, cfg.method_params, cache)
    return cache.compiled - before, time.perf_counter() - t0
