"""The plant node's side of plug and play: it asks a change, collects the agents' reports, decides and applies.

A change that applies at tick ``k_s`` (from the run's schedule, ``[[event]]``, or from outside: ``rdlmpc join`` /
``leave``, a :class:`TopologyRequest` on the launcher's :func:`~rdlmpc.protocol.keys.request_key`) is asked at tick
``k_s -`` :data:`~rdlmpc.plant.topology.CHANGE_LEAD`: the plant publishes the request, the reporters
(:func:`~rdlmpc.plant.topology.reporters`) each design from their own data of that tick in their own process while
the plant keeps ticking, and publish a :class:`TopologyReport` on their own key. The plant decides as soon as every
report is in (:func:`~rdlmpc.agents.replug.decide`, a pure function of the reports, the same the reference loop
applies) and publishes the decision for tick ``k_s``. At ``k_s``, before its measurements: in lockstep it waits for
missing reports up to :data:`REPORT_TIMEOUT` (simulated time waits for the agents); in real time it decides with
what is in, and a missing report refuses the change naming the agent. An accepted change is applied there
(:meth:`~rdlmpc.plant.plant.SystemPlant.switch`, :class:`TopologyApplied`). Each request, decision and applied
change is also a run event (a ``foxglove.Log`` line). The plant is the one node whose key the ACL lets publish them.

A request from outside is checked as it arrives; a bad one (an unknown agent, a join of one present, a leave of one
absent, a change while another is open) is refused at once with its one-line reason, counted
``topology_request_refused``, and nothing changes. A request on another node's key (the ACL lets each node put on
its own) is rejected on receipt, counted ``rejected.topology_not_launcher``; a report from a link that is not a
reporter of an open change, counted ``rejected.topology_report``.
"""

from __future__ import annotations

import importlib
import logging
import queue
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..plant.topology import CHANGE_LEAD, JOIN, Change, initial, request_problem, schedule
from ..protocol.config import RunConfig
from ..protocol.keys import LAUNCHER_SOURCE, agent_node, plant_key, report_key, request_key
from ..protocol.nodes import RECORDER, controllers
from ..protocol.plugplay import TOPOLOGY_TYPES, TopologyApplied, TopologyDecision, TopologyReport, TopologyRequest
from ..protocol.security import LAUNCHER
from ..protocol.transport import NodeTransport
from .plant import SystemPlant

if TYPE_CHECKING:  # imported where used: agents.replug imports every controller (scipy.sparse, Clarabel), which a
    # plant without plug and play, the usual run, would import for nothing at its start
    from ..agents.replug import ChangePlan, Decision, Verdict

log = logging.getLogger("rdlmpc")

#: Lockstep: how long the plant waits at a change's tick for the reports still missing [s] (a report is one eq. 20
#: design per reporter, from a compiled problem; a reporter that never answers refuses the change, named).
REPORT_TIMEOUT = 60.0


def reporter(msg: TopologyReport, n_agents: int) -> int | None:
    """The link of a report's sender (its ``node``, which the transport checked against the key), or None."""
    head, _, index = msg.node.partition("-")
    if head != "agent" or not index.isdigit() or int(index) >= n_agents:
        return None
    return int(index)


def verdict_of(msg: TopologyReport, link: int, system) -> Verdict:
    """The :class:`~rdlmpc.agents.replug.Verdict` a report carries (capacity 0 on the wire: nothing to cover)."""
    from ..agents.replug import Verdict

    return Verdict(
        system.agents[link].name,
        msg.certified,
        msg.what,
        link=link,
        redesigned=msg.redesigned,
        q_lmax=msg.q_lmax,
        beta=msg.beta,
        capacity=msg.capacity if msg.capacity > 0 else float("inf"),
    )


@dataclass
class OpenChange:
    """A change asked and not decided yet."""

    plan: ChangePlan | None
    source: str
    asked: int  #: the tick it was asked at (the reporters' data)
    t0: float  #: wall time it was asked at
    reports: dict[int, TopologyReport] = field(default_factory=dict)


class PlantTopology:
    """The plant's side of plug and play (module docstring)."""

    @staticmethod
    def needed(cfg: RunConfig) -> bool:
        return bool(cfg.event) or any(not a.present for a in cfg.system_spec.agents)

    def __init__(self, cfg: RunConfig, run: str, tr: NodeTransport) -> None:
        # A plant with plug and play imports the redesign now, at its start: imported on the tick that first asks a
        # change (every controller, scipy.sparse, Clarabel), it held that tick's measurements past every deadline
        importlib.import_module("..agents.replug", __package__)
        self.run, self.tr, self.system = run, tr, cfg.system_spec
        self.realtime = cfg.run.mode == "realtime"
        self.n_ticks = cfg.scenario.n_ticks
        self.topology = initial(self.system)
        self.changes: dict[int, Change] = schedule(tuple(cfg.scenario.events), cfg.run.Ts)  #: by the tick they apply
        self.open: dict[int, OpenChange] = {}
        self.decided: dict[int, Decision] = {}
        self.asked: list[TopologyRequest] = []
        self.early: dict[int, list[TopologyReport]] = {}  #: reports that came before their change was asked
        self.k = -1  #: the tick in progress
        for t in TOPOLOGY_TYPES:
            tr.publisher(plant_key(run, t.TOPIC))
        tr.subscribe(request_key(run, LAUNCHER), TopologyRequest)
        for node in (*controllers(cfg.n_agents, False), RECORDER):
            tr.subscribe(request_key(run, node), TopologyRequest, lambda k: "topology_not_launcher")
        for i in range(cfg.n_agents):
            tr.subscribe(report_key(run, agent_node(i)), TopologyReport)

    def file(self, msg) -> bool:
        """Keep an outside request or a report (True), or leave ``msg`` to the plant (False)."""
        if isinstance(msg, TopologyRequest):
            self.asked.append(msg)
            return True
        if isinstance(msg, TopologyReport):
            if msg.k not in self.open and msg.k not in self.decided and msg.k > self.k:
                self.early.setdefault(msg.k, []).append(msg)  # the joiner may report before the plant asks
                return True
            o = self.open.get(msg.k)
            i = reporter(msg, self.system.n_agents)
            if (
                o is None
                or o.plan is None
                or i not in o.plan.reporters
                or i in o.reports
                or (msg.kind, msg.agent) != (o.plan.change.kind, o.plan.change.agent)
            ):
                self.tr.reject(
                    "topology_report",
                    f"report of {msg.node} on {msg.kind} of {msg.agent!r} for tick {msg.k}: no such report expected",
                )
            else:
                o.reports[i] = msg
            return True
        return False

    def before_tick(self, k: int, plant: SystemPlant) -> None:
        """Tick ``k``, before its measurements: requests filed, the change of ``k + CHANGE_LEAD`` asked, open changes
        whose reports are in decided, and the change of ``k`` decided (at the latest) and applied."""
        self.k = k
        for t in sorted(self.open):
            o = self.open[t]
            if o.plan is not None and len(o.reports) == len(o.plan.reporters):
                self._decide(k, t)
        if k in self.open:
            if not self.realtime:
                self._wait_reports(k)
            self._decide(k, k)
        d = self.decided.get(k)
        if d is not None and d.accepted:
            assert d.topology is not None
            self.topology = d.topology
            joiner = self.system.index[d.change.agent] if d.change.kind == JOIN else None
            plant.switch(d.topology, joiner, d.change.x0)
            ch = d.change
            self.tr.publish(
                TopologyApplied(
                    run=self.run, k=k, kind=ch.kind, agent=ch.agent, present=tuple(sorted(d.topology.present))
                )
            )
            self.tr.event("topology_applied", f"{ch.label()} at tick {k}: present {d.topology.names(self.system)}", k=k)
        # asked of the topology in force from k on
        for msg in self.asked:
            self._outside(k, msg)
        self.asked.clear()
        ahead = k + CHANGE_LEAD
        if ahead in self.changes and ahead not in self.open and ahead not in self.decided:
            self._ask(k, ahead, self.changes[ahead], "schedule")

    def _ask(self, k: int, at: int, change: Change, source: str) -> None:
        from ..agents.replug import plan_change

        why = request_problem(self.system, self.topology, change)
        plan = plan_change(self.system, self.topology, change) if why is None else None
        self.open[at] = OpenChange(plan, source, k, time.perf_counter())
        for msg in self.early.pop(at, []):
            self.file(msg)
        x0 = np.zeros(0) if change.x0 is None else change.x0
        self.tr.publish(TopologyRequest(run=self.run, k=at, kind=change.kind, agent=change.agent, x0=x0, source=source))
        self.tr.event("topology_request", f"{change.label()} at tick {at}, asked at tick {k} ({source})", k=k)
        if plan is None:  # a scheduled change the run's earlier refusals made impossible: refused as it stands
            self._decide(k, at)

    def _wait_reports(self, at: int) -> None:
        """Lockstep: take reports from the inbox until every one of the change of ``at`` is in (or the timeout);
        anything else taken meanwhile goes back to the inbox, in order."""
        o = self.open[at]
        other, until = [], time.monotonic() + REPORT_TIMEOUT
        while o.plan is not None and len(o.reports) < len(o.plan.reporters):
            left = until - time.monotonic()
            if left <= 0:
                break
            try:
                msg = self.tr.inbox.get(timeout=left)
            except queue.Empty:
                break
            if not self.file(msg):
                other.append(msg)
        for msg in other:
            self.tr.inbox.put(msg)

    def _decide(self, k: int, at: int) -> None:
        from ..agents.replug import decide

        o = self.open.pop(at)
        ch = o.plan.change if o.plan is not None else self.changes[at]
        problem = None if o.plan is not None else request_problem(self.system, self.topology, ch)
        verdicts = tuple(verdict_of(m, i, self.system) for i, m in sorted(o.reports.items()))
        d = decide(ch, at, problem, o.plan, verdicts)
        self.decided[at] = d
        certified = tuple(v.link for v in verdicts if v.certified)
        self._decision(at, ch, d.accepted, d.reason, d.affected, certified, time.perf_counter() - o.t0, o.source)
        self.tr.event(
            "topology_decision" if d.accepted else "topology_refused",
            f"{d.line()} (asked at tick {o.asked}, decided at tick {k})",
            k=k,
        )
        self.tr.count("topology_accepted" if d.accepted else "topology_refused")
        if not d.accepted:
            log.warning("%s", d.line())

    def _outside(self, k: int, msg: TopologyRequest) -> None:
        change = Change(msg.kind, msg.agent, np.array(msg.x0) if msg.x0.size else None)
        at = k + CHANGE_LEAD
        why = request_problem(self.system, self.topology, change)
        # one change at a time: none open, none scheduled within CHANGE_LEAD ticks of this one's
        busy = sorted({*self.open, *(t for t in self.changes if t >= k and abs(t - at) < CHANGE_LEAD)})
        if why is None and busy:
            why = f"{change.label()}: a change is pending at tick {busy[0]}; ask again after it"
        if why is None and at >= self.n_ticks:
            why = f"{change.label()}: the run ends before tick {at}"
        if why is not None:
            self._decision(k, change, False, why, (), (), 0.0, LAUNCHER_SOURCE)
            self.tr.count("topology_request_refused")
            self.tr.event("topology_refused", f"request at tick {k}: refused: {why}", k=k)
            log.warning("topology request at tick %d refused: %s", k, why)
            return
        self.changes[at] = change
        self._ask(k, at, change, "request")

    def _decision(
        self,
        k: int,
        change: Change,
        accepted: bool,
        reason: str,
        affected: tuple[int, ...],
        certified: tuple[int, ...],
        seconds: float,
        source: str,
    ) -> None:
        self.tr.publish(
            TopologyDecision(
                run=self.run,
                k=k,
                kind=change.kind,
                agent=change.agent,
                accepted=accepted,
                reason=reason,
                affected=affected,
                certified=certified,
                decide_time=seconds,
                source=source,
            )
        )


__all__ = ["REPORT_TIMEOUT", "OpenChange", "PlantTopology", "reporter", "verdict_of"]
