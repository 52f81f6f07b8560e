"""Size limits of a run, checked before anything is built or started.

A config names how big its run is: agents, vertices per agent, ticks (``run.duration / run.Ts``).
Past a limit it is refused in one line (a :class:`~rdlmpc.plant.system.ConfigError`: exit 2) that
names the figure, the limit and the key that raises it: ``[limits]`` in the config. The agents of a
written-out system are counted in the raw tables, before any matrix is checked (validating an agent
takes milliseconds: docs/reliability.md, "Oversized input"), and in a file's text before it is
parsed at all when the file has no ``[limits]`` table of its own (:func:`precount`). The memory a run
needs is checked by the launcher (:func:`~rdlmpc.launch.admission.check_memory`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..plant.validate import ConfigError, integer

__all__ = ["LimitsSection", "check_counts", "precount", "generator_agents"]

#: the default limits: above what the runtime was measured at (N = 64, docs/performance.md), below
#: what parses in seconds and fits a workstation
MAX_AGENTS = 1024
MAX_VERTICES = 256
MAX_TICKS = 1_000_000

_AGENT_TABLE = re.compile(rb"^[ \t]*\[\[[ \t]*agent[ \t]*\]\]", re.MULTILINE)
_LIMITS_TABLE = re.compile(rb"^[ \t]*\[[ \t]*limits[ \t]*\]", re.MULTILINE)


@dataclass(frozen=True)
class LimitsSection:
    """``[limits]``: how big a run may be before it is refused (raise a limit here on purpose).

    Parameters
    ----------
    agents : int
        Most agents a run may have [agents].
    vertices : int
        Most polytope vertices one agent may have [vertices].
    ticks : int
        Most ticks a run may have, ``run.duration / run.Ts`` [ticks].
    memory : float
        Most memory the launcher may plan for a run: its plant's buffers, its recorder's and every node
        process (``rdlmpc run``); 0: the machine's physical memory [MB].
    """

    agents: int = MAX_AGENTS
    vertices: int = MAX_VERTICES
    ticks: int = MAX_TICKS
    memory: float = 0.0

    def __post_init__(self) -> None:
        for name in ("agents", "vertices", "ticks"):
            integer(f"limits.{name}", getattr(self, name), 1)
        m = self.memory
        if not isinstance(m, (int, float)) or isinstance(m, bool) or not 0 <= m < float("inf"):
            raise ConfigError(f"limits.memory: expected a number of MB >= 0, got {self.memory!r}")


def _refuse(what: str, figure: float, limit: float, key: str) -> ConfigError:
    return ConfigError(
        f"{what}: {figure:,.0f} is over the limit of {limit:,.0f} (raise it on purpose with [limits] {key} = ...)"
    )


def check_counts(
    limits: LimitsSection, *, agents: int | None = None, vertices: int | None = None, ticks: float | None = None
) -> None:
    """Refuse the first count over its limit (None: not known yet)."""
    if agents is not None and agents > limits.agents:
        raise _refuse("agents", agents, limits.agents, "agents")
    if vertices is not None and vertices > limits.vertices:
        raise _refuse("vertices of one agent", vertices, limits.vertices, "vertices")
    if ticks is not None and ticks > limits.ticks:
        raise _refuse("ticks (run.duration / run.Ts)", ticks, limits.ticks, "ticks")


def precount(raw: bytes, where: str) -> None:
    """Refuse a config file whose text has more ``[[agent]]`` tables than the default limit, before it is
    parsed, unless it has a ``[limits]`` table (then it is parsed and counted exactly)."""
    if _LIMITS_TABLE.search(raw):
        return
    n = len(_AGENT_TABLE.findall(raw))
    if n > MAX_AGENTS:
        raise ConfigError(f"{where}: " + str(_refuse("agents", n, MAX_AGENTS, "agents")))


def generator_agents(spec: object) -> int | None:
    """How many agents a generator's table makes, from its size fields alone (None: not a generator)."""
    for name in ("n_links", "n_vehicles", "n"):
        n = getattr(spec, name, None)
        if isinstance(n, int):
            return n
    rows, cols = getattr(spec, "rows", None), getattr(spec, "cols", None)
    if isinstance(rows, int) and isinstance(cols, int):
        return rows * cols
    return None
