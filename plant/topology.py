"""Plug and play: which agents and couplings are in force at a tick, and the system restricted to them.

A system may hold agents that are not there at the start (``present = false``): they join later, and
agents present may leave. The run's schedule of such changes is its ``[[event]]`` tables (:class:`Event`),
and the same changes may be requested from outside a running run. What is in force at a tick is a
:class:`Topology`: the agents present and the couplings in force. A coupling is in force only when both its
agents are present; one marked ``present = false`` only once one of its agents (re)joins. A join brings
every coupling between the joiner and the agents present into force, a leave takes every coupling of the
leaver out of force.

Agents keep their index across changes (link keys, messages and recordings name agents by it): the system
in force (:func:`in_force`) has every agent and only the couplings in force, and an absent agent is a
subsystem with no dynamics (its state held at zero by the plant, no input, no cost).

Which agents a change touches (:func:`affected`): the agents present after it whose set of
(in-)neighbours it changes, plus the joiner. Only they redesign (:mod:`~rdlmpc.agents.replug`); an agent
whose only change is a new out-neighbour keeps its model: a coupling ``i -> j`` enters ``j``'s dynamics,
not ``i``'s. The agents that hear a redesigned one keep their model too, but its certified set is new to
them: they report whether their interaction bound covers it (:func:`reporters`).

A change is asked at tick ``k_s -`` :data:`CHANGE_LEAD` and applied at ``k_s``: the reporters design from their
estimates of the asking tick while the run goes on, and the decision comes before ``k_s``.

Pure code: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .system import System
from .validate import Array, ConfigError, as_vector, check_keys

JOIN, LEAVE = "join", "leave"
#: A change at ``at`` seconds applies at the first tick ``k`` with ``k Ts >= at``, within this share of a
#: sample (a time written as ``10.0`` with ``Ts = 0.1`` is tick 100, not 101, whatever its binary rounding).
TICK_TOLERANCE = 1e-9
EVENT_KEYS = ("at", "join", "leave", "x0")
#: Ticks from a change's request (the tick whose estimates the reporters design from) to the tick it applies at:
#: the reports are computed after the agents' step of the request's tick and the decision must reach every agent
#: before it measures at the applying tick, so one tick in between to compute and report.
CHANGE_LEAD = 3


@dataclass(frozen=True)
class Change:
    """One change of the topology: agent ``agent`` joins (at state ``x0``) or leaves."""

    kind: str  #: :data:`JOIN` or :data:`LEAVE`
    agent: str
    #: the joiner's state as it joins (``(n_x,)``); None: the agent's ``x0`` of the system file
    x0: Array | None = None

    def label(self) -> str:
        return f"{self.kind} of {self.agent!r}"


@dataclass(frozen=True)
class Event:
    """``[[event]]``: a change of the topology scheduled in a run (plug and play).

    Parameters
    ----------
    at : float
        Simulated time of the change [s]; it applies at the first tick ``k`` with ``k Ts >= at``, at least tick 3:
        it is asked 3 ticks before (``CHANGE_LEAD``) and decided on the agents' estimates of then.
    join : str, optional
        The agent that joins (``present = false`` in the system, or one that left before); not with ``leave``.
    leave : str, optional
        The agent that leaves (present at that time); not with ``join``.
    x0 : sequence of float, optional
        The joining agent's state as it joins, in its state units; default its ``x0`` of the system file.
    """

    at: float
    join: str | None = None
    leave: str | None = None
    x0: tuple[float, ...] | None = None

    @property
    def change(self) -> Change:
        if self.join is not None:
            return Change(JOIN, self.join, None if self.x0 is None else np.array(self.x0, dtype=float))
        assert self.leave is not None
        return Change(LEAVE, self.leave)

    def tick(self, Ts: float) -> int:
        return max(CHANGE_LEAD, math.ceil(self.at / Ts - TICK_TOLERANCE))

    def as_config(self) -> dict[str, Any]:
        out: dict[str, Any] = {"at": self.at}
        out.update({"join": self.join} if self.join is not None else {"leave": self.leave})
        if self.x0 is not None:
            out["x0"] = list(self.x0)
        return out


@dataclass(frozen=True)
class TopologySection:
    """``[topology]``: which of the system's agents are absent at the start of a run (plug and play).

    Parameters
    ----------
    absent : sequence of str
        Names of agents absent at the start, for a generated system (``[platoon]``, ``[grid]``, ...) whose
        agents have no ``present`` key; they join by an ``[[event]]`` or a request. A written-out system may
        say ``present = false`` on the agent instead [-].
    """

    absent: tuple[str, ...] = ()

    def apply(self, system: System) -> System:
        """``system`` with the agents of :attr:`absent` marked ``present = false``."""
        if not self.absent:
            return system
        names = [a.name for a in system.agents]
        for name in self.absent:
            if name not in names:
                raise ConfigError(
                    f"topology.absent: no agent named {name!r} in the system (agents: {', '.join(names)})"
                )
        agents = tuple(replace(a, present=False) if a.name in self.absent else a for a in system.agents)
        return replace(system, agents=agents)


@dataclass(frozen=True)
class Topology:
    """What is in force: the indices of the agents present and of the couplings in force (``system.couplings``)."""

    present: frozenset[int]
    couplings: frozenset[int]

    def names(self, system: System) -> tuple[str, ...]:
        return tuple(a.name for i, a in enumerate(system.agents) if i in self.present)


def initial(system: System) -> Topology:
    """The topology at tick 0: the agents with ``present = true``, the couplings marked present between them."""
    present = frozenset(i for i, a in enumerate(system.agents) if a.present)
    return Topology(
        present,
        frozenset(
            e
            for e, c in enumerate(system.couplings)
            if c.present and system.index[c.src] in present and system.index[c.dst] in present
        ),
    )


def request_problem(system: System, topo: Topology, change: Change) -> str | None:
    """Why ``change`` cannot be asked of ``topo`` (a bad request: one line), or None."""
    names = [a.name for a in system.agents]
    if change.kind not in (JOIN, LEAVE):
        return f"unknown change {change.kind!r} (join or leave)"
    if change.agent not in names:
        return f"{change.label()}: no agent named {change.agent!r} in the system (agents: {', '.join(names)})"
    i = names.index(change.agent)
    if change.kind == JOIN and i in topo.present:
        return f"{change.label()}: the agent is present already"
    if change.kind == LEAVE and i not in topo.present:
        return f"{change.label()}: the agent is not present"
    if change.kind == LEAVE and len(topo.present) == 1:
        return f"{change.label()}: it is the last agent present"
    if change.x0 is not None and np.shape(change.x0) != (system.agents[i].n_x,):
        return f"{change.label()}: x0 has shape {np.shape(change.x0)}, the agent has {system.agents[i].n_x} states"
    return None


def after(system: System, topo: Topology, change: Change) -> Topology:
    """The topology once ``change`` is applied (it must pass :func:`request_problem`)."""
    why = request_problem(system, topo, change)
    if why is not None:
        raise ValueError(why)
    i = system.index[change.agent]
    ends = [(system.index[c.src], system.index[c.dst]) for c in system.couplings]
    if change.kind == LEAVE:
        return Topology(topo.present - {i}, frozenset(e for e in topo.couplings if i not in ends[e]))
    present = topo.present | {i}
    joined = {e for e, (s, d) in enumerate(ends) if i in (s, d) and s in present and d in present}
    return Topology(present, topo.couplings | joined)


def in_force(system: System, topo: Topology) -> System:
    """``system`` with only the couplings in force (every agent kept, at its index)."""
    if len(topo.couplings) == len(system.couplings):
        return system
    return System(
        agents=system.agents,
        couplings=tuple(c for e, c in enumerate(system.couplings) if e in topo.couplings),
        time=system.time,
        name=system.name,
    )


def start_system(system: System, i: int) -> System:
    """The system agent ``i`` is built for at the start of a run: the one in force at tick 0, or for an agent
    absent then (rebuilt when it joins, never stepped before) the whole system, whose agents' shapes a run
    without changes has too (their compiled problems are shared)."""
    topo = initial(system)
    return in_force(system, topo) if i in topo.present else system


def neighbours(system: System, topo: Topology, i: int) -> frozenset[int]:
    """Agent ``i``'s (in-)neighbours in force."""
    return frozenset(
        system.index[c.src] for e, c in enumerate(system.couplings) if e in topo.couplings and system.index[c.dst] == i
    )


def affected(system: System, old: Topology, new: Topology) -> tuple[int, ...]:
    """The agents present in ``new`` whose (in-)neighbours differ from ``old``'s, and any agent that joins."""
    return tuple(
        i
        for i in sorted(new.present)
        if i not in old.present or neighbours(system, old, i) != neighbours(system, new, i)
    )


def reporters(system: System, old: Topology, new: Topology) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """``(redesign, check)``: the agents that redesign (:func:`affected`) and the other agents present after the
    change that hear one of them (its certified set is new to them: docs/modelling.md, "The decision")."""
    redesign = affected(system, old, new)
    hit = set(redesign)
    check = tuple(i for i in sorted(new.present) if i not in hit and neighbours(system, new, i) & hit)
    return redesign, check


def events_from_tables(system: System, tables: Any, Ts: float, n_ticks: int) -> tuple[Event, ...]:
    """Validate the ``[[event]]`` tables against ``system``: one line naming the event and what is wrong.

    Each names a join or a leave of an agent of the system; the schedule, applied in order as if every change
    were accepted, joins only agents absent and removes only agents present; one change per tick, inside the
    run (ticks :data:`CHANGE_LEAD` .. ``n_ticks - 1``), at least :data:`CHANGE_LEAD` ticks apart.
    """
    if not isinstance(tables, list):
        raise ConfigError("event: expected an array of [[event]] tables")
    events = []
    for e, t in enumerate(tables):
        where = f"event[{e}]"
        t = check_keys(where, t, EVENT_KEYS, ("at",))
        at = t["at"]
        if isinstance(at, bool) or not isinstance(at, (int, float)) or not math.isfinite(at) or at <= 0:
            raise ConfigError(f"{where}.at: expected a time > 0 [s], got {at!r}")
        if ("join" in t) == ("leave" in t):
            raise ConfigError(f'{where}: expected exactly one of join = "NAME" or leave = "NAME"')
        name = t.get("join", t.get("leave"))
        if not isinstance(name, str):
            raise ConfigError(f"{where}.{'join' if 'join' in t else 'leave'}: expected an agent's name, got {name!r}")
        x0 = None
        if "x0" in t:
            if "join" not in t:
                raise ConfigError(f"{where}.x0: only a join has an initial state")
            if name in [a.name for a in system.agents]:
                x0 = tuple(as_vector(f"{where}.x0", t["x0"], system.agents[system.index[name]].n_x).tolist())
        events.append(Event(at=float(at), join=t.get("join"), leave=t.get("leave"), x0=x0))
    topo, ticks = initial(system), {}
    for e, ev in sorted(enumerate(events), key=lambda p: p[1].at):
        k = ev.tick(Ts)
        if k >= n_ticks:
            raise ConfigError(f"event[{e}].at: {ev.at} s is tick {k}, after the run's last tick {n_ticks - 1}")
        if k in ticks:
            raise ConfigError(f"event[{e}].at: tick {k} already has event[{ticks[k]}] (one change per tick)")
        close = [t for t in ticks if abs(t - k) < CHANGE_LEAD]
        if close:
            raise ConfigError(
                f"event[{e}].at: tick {k} is within {CHANGE_LEAD} ticks of event[{ticks[close[0]]}]'s "
                f"tick {close[0]} (a change is asked {CHANGE_LEAD} ticks before it applies, after the "
                "one before it applied)"
            )
        ticks[k] = e
        why = request_problem(system, topo, ev.change)
        if why is not None:
            raise ConfigError(f"event[{e}]: {why}")
        topo = after(system, topo, ev.change)
    return tuple(events)


def schedule(events: tuple[Event, ...], Ts: float) -> dict[int, Change]:
    """The changes by the tick they are decided and applied at."""
    return {ev.tick(Ts): ev.change for ev in events}


__all__ = [
    "CHANGE_LEAD",
    "EVENT_KEYS",
    "JOIN",
    "LEAVE",
    "TICK_TOLERANCE",
    "Change",
    "Event",
    "Topology",
    "TopologySection",
    "affected",
    "after",
    "events_from_tables",
    "in_force",
    "initial",
    "neighbours",
    "reporters",
    "request_problem",
    "schedule",
    "start_system",
]
