"""An agent node's side of plug and play: it follows the plant's decisions on the run's changes of the topology.

The launcher starts every agent that may ever be present. An agent absent at a tick waits idle (its liveliness
up, publishing nothing the plant uses: the plant sends it no measurement). At a tick with a scheduled change
(``[[event]]``) an agent present waits, before it measures, for the plant's :class:`TopologyDecision` of that
tick (the plant publishes it before the tick's measurements; the wait only orders the two keys). When the change
is accepted, the agents it affects rebuild exactly as the reference loop does
(:meth:`~rdlmpc.agents.replug.Replugging.rebuild_one`: the same build, the own filter carried over), the joiner
starts at the change's tick and a leaver goes idle; refused, nothing changes. The decision itself is the plant's
alone (the ACL lets no other node publish it); an agent checks it against its own copy of the schedule and
topology, and one it cannot match is counted (``topology_mismatch``), logged and ignored.
"""

from __future__ import annotations

import logging

import numpy as np

from ..plant.topology import Change, affected, after, request_problem
from ..protocol.config import RunConfig
from ..protocol.keys import LAUNCHER_SOURCE, plant_key
from ..protocol.plugplay import TopologyDecision, TopologyRequest
from .agent import LinkAgent
from .compiled import ProblemCache
from .replug import Decision, Replugging

log = logging.getLogger("rdlmpc")


def needed(cfg: RunConfig) -> bool:
    """Whether a run's topology may change (an ``[[event]]``, or an agent absent at the start)."""
    return bool(cfg.event) or any(not a.present for a in cfg.system_spec.agents)


def potential_neighbours(cfg: RunConfig, link: int) -> tuple[int, ...]:
    """Every agent that may ever be an (in-)neighbour of ``link``: the sources of its couplings in the whole system."""
    return cfg.system_spec.neighbours(link)


class AgentTopology:
    """What one agent node knows of the topology, and the agent it steps at its current tick."""

    def __init__(self, cfg: RunConfig, link: int, agent: LinkAgent, cache: ProblemCache | None) -> None:
        self.pnp = Replugging(cfg.run.method, cfg.system_spec, cfg.scenario, cfg.method_params, cache)
        self.link, self.agent = link, agent
        self.pending = sorted(self.pnp.changes)  #: ticks of the scheduled changes not handled yet
        self.decisions: dict[int, TopologyDecision] = {}
        self.hears = frozenset(potential_neighbours(cfg, link))
        self.tr = None
        self.plan_inputs = cfg.run.input_plans

    def start(self, st) -> None:
        """An agent absent at the start has no tick of its own until it joins (``st.next_k`` None): no message is
        too far ahead for it, however long it waits."""
        if not self.present:
            st.next_k = None

    def subscribe(self, tr, run: str) -> None:
        self.tr = tr
        tr.subscribe(plant_key(run, TopologyDecision.TOPIC), TopologyDecision)
        tr.subscribe(plant_key(run, TopologyRequest.TOPIC), TopologyRequest)

    def take(self, msg) -> bool:
        """File ``msg`` if it is a decision (True), else leave it to the node (False)."""
        if isinstance(msg, TopologyRequest):
            if msg.source == "request":  # from outside, announced by the plant ahead of its tick
                self._announced(msg)
            return True
        if not isinstance(msg, TopologyDecision):
            # absent, an agent files nothing of its neighbours for ticks before the next change (it has no tick to
            # use them in); from that tick on it keeps them: it may join there
            return not self.present and getattr(msg, "TOPIC", "") in ("estimate", "plan") and \
                (not self.pending or msg.k < self.pending[0])
        if msg.source == LAUNCHER_SOURCE:
            return True  # a request from outside refused as it came: nothing changes, nothing to follow
        if msg.k in self.pending and msg.k not in self.decisions:
            self.decisions[msg.k] = msg
        else:
            self._mismatch(f"decision for tick {msg.k}, which has no change pending here")
        return True

    def _announced(self, msg: TopologyRequest) -> None:
        """A change from outside, to be decided at tick ``msg.k``: this agent waits for that decision there."""
        if msg.k in self.pending or msg.k in self.pnp.changes:
            self._mismatch(f"a second change announced for tick {msg.k}")
            return
        self.pnp.changes[msg.k] = Change(msg.kind, msg.agent, np.array(msg.x0) if msg.x0.size else None)
        self.pending = sorted((*self.pending, msg.k))

    @property
    def present(self) -> bool:
        return self.link in self.pnp.topology.present

    def gate(self, st) -> LinkAgent | None:
        """The agent to step at ``st.next_k``, rebuilt when a change applies there; None: wait (absent, or the
        decision of this tick not in yet)."""
        while self.pending:
            t = self.pending[0]
            if self.present and st.next_k is not None and st.next_k < t:
                break  # the change is ahead
            msg = self.decisions.pop(t, None)
            if msg is None:
                return None  # present: this tick waits for its decision; absent: idle until it comes
            self.pending.pop(0)
            self._apply(st, t, msg)
        return self.agent if self.present else None

    def _apply(self, st, t: int, msg: TopologyDecision) -> None:
        system, topo = self.pnp.system, self.pnp.topology
        change = self.pnp.changes[t]
        if (msg.kind, msg.agent) != (change.kind, change.agent):
            self._mismatch(f"tick {t}: the plant decided on {msg.kind} of {msg.agent!r}, the schedule has "
                           f"{change.label()}")
            return
        if not msg.accepted or request_problem(system, topo, change) is not None:
            return
        new = after(system, topo, change)
        hit = affected(system, topo, new)
        if tuple(msg.affected) != hit:
            self._mismatch(f"tick {t}: the plant's affected links {list(msg.affected)}, here {list(hit)}")
        was_present = self.present
        d = Decision(change, t, True, msg.reason, hit, (), new)
        self.pnp.topology = new
        if self.link in hit:
            self.agent = self.pnp.rebuild_one(d, self.link, self.agent if was_present else None)
            self.agent.plan_inputs = self.plan_inputs
        if not self.present:  # left (or refused to join): no tick of its own, so no message is too far ahead
            st.next_k = None
        if self.present and not was_present:  # joins at t: its ticks start there
            st.next_k = t
            for k in [k for k in st.measurements if k < t]:
                st.measurements.pop(k)
                st.arrived.pop(k, None)
        if self.tr is not None:
            self.tr.event("topology_followed", f"{change.label()} at tick {t}"
                          + (": redesigned" if self.link in hit else ""), k=t)

    def _mismatch(self, what: str) -> None:
        log.warning("topology: %s; ignored", what)
        if self.tr is not None:
            self.tr.count("topology_mismatch")


__all__ = ["AgentTopology", "needed", "potential_neighbours"]
