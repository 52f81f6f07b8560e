"""The replay of a recording whose topology changed (plug and play): what was in force at each tick.

From the recording alone: the run's system (its config) and the plant's ``TopologyApplied`` messages give the
topology in force at every tick (:mod:`~rdlmpc.plant.topology`), so each certificate is re-checked against the
vertices of the system in force at its tick (the couplings an agent had then, its neighbours' blocks in ``D``),
an absent agent's link-ticks are not counted as inputs or as missing messages, and each request, decision and
applied change is reported in one line.
"""

from __future__ import annotations

from bisect import bisect_right

from ..plant.discrete import AgentModel, DiscreteSystem, discretise
from ..plant.topology import Change, Topology, after, in_force, initial, request_problem
from ..protocol.plugplay import TopologyApplied, TopologyDecision, TopologyRequest


class ReplayTopology:
    """The topology in force at each tick of a recording, and the vertices each agent's certificate is about."""

    def __init__(self, cfg, log) -> None:
        self.system, self.Ts = cfg.system_spec, cfg.run.Ts
        topo = initial(self.system)
        self.ticks, self.topologies = [0], [topo]
        self.lines: list[str] = []
        self.refused = 0
        for _, _, m in log.messages:
            if isinstance(m, TopologyRequest):
                self.lines.append(f"tick {m.k}: request {m.kind} of {m.agent!r} ({m.source})")
            elif isinstance(m, TopologyDecision):
                self.refused += not m.accepted
                self.lines.append(
                    f"tick {m.k}: {'applied' if m.accepted else 'refused'}: {m.reason} "
                    f"(decided in {m.decide_time * 1e3:.0f} ms)"
                )
            elif isinstance(m, TopologyApplied):
                change = Change(m.kind, m.agent)
                why = request_problem(self.system, topo, change)
                if why is not None or m.k <= self.ticks[-1]:
                    self.lines.append(
                        f"tick {m.k}: applied change not consistent with the recording: "
                        f"{why or 'out of order'}; ignored"
                    )
                    continue
                topo = after(self.system, topo, change)
                self.ticks.append(m.k)
                self.topologies.append(topo)
        self._discrete: dict[int, DiscreteSystem] = {}

    @classmethod
    def of(cls, cfg, log) -> "ReplayTopology | None":
        """None for a recording of a fixed topology (every agent present throughout, no change)."""
        fixed = not cfg.event and all(a.present for a in cfg.system_spec.agents)
        return None if fixed else cls(cfg, log)

    def _epoch(self, k: int) -> int:
        return bisect_right(self.ticks, k) - 1

    def at(self, k: int) -> Topology:
        return self.topologies[self._epoch(k)]

    def present(self, i: int, k: int) -> bool:
        return i in self.at(k).present

    def vertices(self, i: int, k: int) -> tuple[AgentModel, ...]:
        """Agent ``i``'s vertices in the system in force at tick ``k``."""
        e = self._epoch(k)
        if e not in self._discrete:
            self._discrete[e] = discretise(in_force(self.system, self.topologies[e]), self.Ts)
        return self._discrete[e].vertices[i]


__all__ = ["ReplayTopology"]
