"""An agent node's side of plug and play: it reports on the run's changes of the topology and follows the plant's
decisions.

The launcher starts every agent that may ever be present. An agent absent at a tick waits idle (its liveliness
up, publishing nothing the plant uses: the plant sends it no measurement). A change that applies at tick ``k_s`` is
asked at ``k_s -`` :data:`~rdlmpc.plant.topology.CHANGE_LEAD` (the agent knows the run's schedule; a change from
outside the plant announces). Once this agent has stepped the asking tick, if it is a reporter of the change
(:func:`~rdlmpc.plant.topology.reporters`) it designs from its own data of that tick
(:func:`~rdlmpc.agents.replug.report`; the joiner from the start's data, once the plant's request is in) in a
worker thread, so its ticks go on,
and publishes the :class:`TopologyReport` on its own key. Before it measures at ``k_s`` it waits for the plant's
:class:`TopologyDecision` of that tick (normally in already). When the change is accepted, the agents that
redesigned rebuild exactly as the reference loop does (:meth:`~rdlmpc.agents.replug.Replugging.rebuild_one`: the
same build, the own filter carried over), the joiner starts at ``k_s`` and a leaver goes idle; refused, nothing
changes. The decision itself is the plant's alone (the ACL lets no other node publish it); an agent checks it
against its own copy of the schedule and topology, and one it cannot match is counted (``topology_mismatch``),
logged and ignored.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from ..plant.topology import CHANGE_LEAD, JOIN, Change, request_problem
from ..protocol.config import RunConfig
from ..protocol.keys import LAUNCHER_SOURCE, agent_node, plant_key, report_key
from ..protocol.plugplay import TopologyDecision, TopologyReport, TopologyRequest
from .agent import LinkAgent
from .compiled import ProblemCache
from .replug import Decision, Replugging, Verdict, plan_change, report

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
        self.pending = sorted(self.pnp.changes)  #: ticks of the changes not applied (or refused) yet
        self.decisions: dict[int, TopologyDecision] = {}
        self.reported: set[int] = set()  #: ticks of the changes this agent reported on (or has nothing to say)
        self.asked: set[int] = set()  #: ticks of the changes the plant has asked (its TopologyRequest is in)
        self.hears = frozenset(potential_neighbours(cfg, link))
        self.tr = None
        self.run = ""
        self.plan_inputs = cfg.run.input_plans
        self._pool: ThreadPoolExecutor | None = None
        self._work: tuple[int, Future] | None = None

    def start(self, st) -> None:
        """An agent absent at the start has no tick of its own until it joins (``st.next_k`` None): no message is
        too far ahead for it, however long it waits."""
        if not self.present:
            st.next_k = None
            self._warm()

    def _warm(self) -> None:
        """An absent agent has its wait to spend: it makes its report on its own first scheduled join once, ahead
        and thrown away, so that the first use of its imports, compiled problems and solvers is paid before the
        plant asks (the report it publishes is made afresh when asked, from the same data: the same bits)."""
        name = self.pnp.system.agents[self.link].name
        t = next(
            (t for t in self.pending if (self.pnp.changes[t].kind, self.pnp.changes[t].agent) == (JOIN, name)), None
        )
        if t is None:
            return
        system, topo, change = self.pnp.system, self.pnp.topology, self.pnp.changes[t]
        if request_problem(system, topo, change) is not None:
            return
        plan = plan_change(system, topo, change)
        if self.link not in plan.reporters:
            return
        p = self.pnp
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="redesign")
        self._pool.submit(report, p.method, system, plan, self.link, None, (), p.Ts, p.noise, p.params, p.cache)

    def subscribe(self, tr, run: str) -> None:
        self.tr, self.run = tr, run
        tr.subscribe(plant_key(run, TopologyDecision.TOPIC), TopologyDecision)
        tr.subscribe(plant_key(run, TopologyRequest.TOPIC), TopologyRequest)
        tr.publisher(report_key(run, agent_node(self.link)))

    def take(self, msg) -> bool:
        """File ``msg`` if it is a decision (True), else leave it to the node (False)."""
        if isinstance(msg, TopologyRequest):
            if msg.source == "request":  # from outside, announced by the plant as it asks it
                self._announced(msg)
            self.asked.add(msg.k)
            return True
        if not isinstance(msg, TopologyDecision):
            # absent, an agent files nothing of its neighbours for ticks before the next change (it has no tick to
            # use them in); from that tick on it keeps them: it may join there
            return (
                not self.present
                and getattr(msg, "TOPIC", "") in ("estimate", "plan")
                and (not self.pending or msg.k < self.pending[0])
            )
        if msg.source == LAUNCHER_SOURCE:
            return True  # a request from outside refused as it came: nothing changes, nothing to follow
        if msg.k in self.pending and msg.k not in self.decisions:
            self.decisions[msg.k] = msg
        else:
            self._mismatch(f"decision for tick {msg.k}, which has no change pending here")
        return True

    def _announced(self, msg: TopologyRequest) -> None:
        """A change from outside, to apply at tick ``msg.k``: this agent reports on it and waits there."""
        if msg.k in self.pending or msg.k in self.pnp.changes:
            self._mismatch(f"a second change announced for tick {msg.k}")
            return
        self.pnp.changes[msg.k] = Change(msg.kind, msg.agent, np.array(msg.x0) if msg.x0.size else None)
        self.pending = sorted((*self.pending, msg.k))

    @property
    def present(self) -> bool:
        return self.link in self.pnp.topology.present

    def _report(self, st) -> None:
        """Start this agent's report on the next change once it has stepped the asking tick (an absent one: at once),
        and publish a finished one."""
        if self._work is not None and self._work[1].done():
            t, fut = self._work
            self._work = None
            v, seconds, fresh = fut.result()
            if v.redesigned and v.certified:
                self.pnp.designed[(t, self.link)] = fresh
            ch = self.pnp.changes[t]
            self.tr.publish(
                TopologyReport(
                    run=self.run,
                    k=t,
                    kind=ch.kind,
                    agent=ch.agent,
                    node=agent_node(self.link),
                    redesigned=v.redesigned,
                    certified=v.certified,
                    what=v.what,
                    q_lmax=v.q_lmax,
                    beta=v.beta,
                    capacity=v.capacity if math.isfinite(v.capacity) else 0.0,
                    report_time=seconds,
                )
            )
            self.tr.event(
                "topology_reported",
                f"{ch.label()} at tick {t}: " + ("certified" if v.certified else f"cannot certify: {v.what}"),
                k=t - CHANGE_LEAD,
            )
        if not self.pending or self._work is not None or self.tr is None:
            return
        t = self.pending[0]
        # present: once it has stepped the asking tick; absent (the joiner): once the plant has asked, so that its
        # report cannot come before the plant listens
        if t in self.reported or (
            st.next_k is None or st.next_k <= t - CHANGE_LEAD if self.present else t not in self.asked
        ):
            return
        self.reported.add(t)
        system, topo, change = self.pnp.system, self.pnp.topology, self.pnp.changes[t]
        if request_problem(system, topo, change) is not None:
            return
        plan = plan_change(system, topo, change)
        if self.link not in plan.reporters:
            return
        obs = self.agent.last_observation if self.present else None
        nbs = self.agent.neighbours if self.present else ()
        p = self.pnp
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="redesign")

        def work() -> tuple[Verdict, float, LinkAgent]:
            t0 = time.perf_counter()
            v, fresh = report(p.method, system, plan, self.link, obs, nbs, p.Ts, p.noise, p.params, p.cache)
            return v, time.perf_counter() - t0, fresh

        fut = self._pool.submit(work)
        inbox = self.tr.inbox
        fut.add_done_callback(lambda _f: inbox.put(None))  # wakes the node's loop, which publishes the report
        self._work = (t, fut)

    def gate(self, st) -> LinkAgent | None:
        """The agent to step at ``st.next_k``, rebuilt when a change applies there; None: wait (absent, or the
        decision of this tick not in yet)."""
        self._report(st)
        while self.pending:
            t = self.pending[0]
            if self.present and st.next_k is not None and st.next_k < t:
                break  # the change is ahead
            msg = self.decisions.pop(t, None)
            if msg is None:
                return None  # present: this tick waits for its decision; absent: idle until it comes
            self.pending.pop(0)
            self._apply(st, t, msg)
            self._report(st)
        return self.agent if self.present else None

    def _apply(self, st, t: int, msg: TopologyDecision) -> None:
        system, topo = self.pnp.system, self.pnp.topology
        change = self.pnp.changes[t]
        if (msg.kind, msg.agent) != (change.kind, change.agent):
            self._mismatch(
                f"tick {t}: the plant decided on {msg.kind} of {msg.agent!r}, the schedule has {change.label()}"
            )
            return
        if not msg.accepted or request_problem(system, topo, change) is not None:
            return
        plan = plan_change(system, topo, change)
        if tuple(msg.affected) != plan.redesign:
            self._mismatch(f"tick {t}: the plant's affected links {list(msg.affected)}, here {list(plan.redesign)}")
        was_present = self.present
        d = Decision(change, t, True, msg.reason, plan.redesign, (), plan.new, plan.check)
        self.pnp.topology = plan.new
        if self.link in plan.redesign:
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
            self.tr.event(
                "topology_followed",
                f"{change.label()} at tick {t}" + (": redesigned" if self.link in plan.redesign else ""),
                k=t,
            )

    def _mismatch(self, what: str) -> None:
        log.warning("topology: %s; ignored", what)
        if self.tr is not None:
            self.tr.count("topology_mismatch")


__all__ = ["AgentTopology", "needed", "potential_neighbours"]
