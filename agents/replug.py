"""Plug and play, the controllers' side: the redesign of the agents a change touches, and the decision.

A change of the topology (:mod:`~rdlmpc.plant.topology`) goes in two phases (Riverso, Farina and
Ferrari-Trecate; Aboudonia et al. 2022):

* **Redesign** (:func:`redesign`): exactly the agents whose (in-)neighbours change, and the joiner, are
  built again for the system in force after the change (:func:`~rdlmpc.agents.build.link_agent`, as every
  node builds its agent) and their LMI is solved once at the design point, the states at the tick of the
  change (the joiner at its initial state): RD-LMPC's eq. 20 with the new couplings and the new neighbours'
  bounds (:func:`~rdlmpc.agents.feasibility.certificate_at_start`), accepted by the eigenvalue check at the
  returned values, never by the solver's status. Methods without an LMI (D-MPC, L1) redesign their
  controller only; what they must pass is each affected agent's PBH test.
* **Decision** (:func:`decide`): the change applies at its tick only if every affected agent certified;
  otherwise it is refused with one line naming the first agent that failed and what failed, and the run goes
  on with the topology it had.

Once applied, :func:`rebuild` gives each affected agent its controller and filter for the new system,
carrying over its own filter's state (:meth:`~rdlmpc.agents.agent.LinkAgent.carry_from`); the reference
loop and the agent node call the same function, so a lockstep run stays equal to the reference bit for bit.

Pure: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..plant.discrete import DiscreteSystem, discretise
from ..plant.stabilisability import model_defects
from ..plant.system import System
from ..plant.topology import JOIN, Change, Topology, affected, after, in_force, request_problem, start_system
from ..plant.uncertainty import NoiseSpec
from ..plant.validate import Array
from .agent import LinkAgent
from .base import LMICertificate
from .build import link_agent
from .compiled import ProblemCache
from .feasibility import certificate_at_start, feasible_at_start
from .methods import MethodParams, check_method


@dataclass(frozen=True)
class Verdict:
    """One affected agent's redesign: whether it certified, and what failed when not."""

    agent: str
    certified: bool
    what: str  #: one clause: what failed (empty when certified)
    certificate: LMICertificate | None = None  #: the solve at the design point (RD-LMPC), as returned


@dataclass(frozen=True)
class Decision:
    """The outcome of a request: the change, the tick it applies at, accepted or refused and why."""

    change: Change
    tick: int
    accepted: bool
    reason: str  #: one line; for an accepted change which agents redesigned
    affected: tuple[int, ...] = ()
    verdicts: tuple[Verdict, ...] = ()
    #: the topology in force from ``tick`` on (the old one when refused)
    topology: Topology | None = None

    def line(self) -> str:
        head = "applied" if self.accepted else "refused"
        return f"{self.change.label()} at tick {self.tick}: {head}: {self.reason}"


def design_system(system: System, topo: Topology, states: Array, change: Change) -> System:
    """The system in force under ``topo`` with every agent's ``x0`` at the design point: ``states`` (the stacked
    true state at the tick) for the agents present, the joiner at its state as it joins."""
    sys_f = in_force(system, topo)
    agents = []
    for i, (a, sl) in enumerate(zip(sys_f.agents, sys_f.state_slices)):
        x0 = np.asarray(states, dtype=float)[sl]
        if change.kind == JOIN and a.name == change.agent:
            x0 = a.x0 if change.x0 is None else np.asarray(change.x0, dtype=float)
        agents.append(replace(a, x0=x0) if i in topo.present else a)
    return replace(sys_f, agents=tuple(agents))


def redesign(method: str, system: System, old: Topology, change: Change, states: Array, Ts: float,
             noise: NoiseSpec, params: MethodParams, cache: ProblemCache | None = None
             ) -> tuple[tuple[int, ...], tuple[Verdict, ...], Topology]:
    """``(affected agents, their verdicts, the topology after the change)``: each affected agent's controller
    built for the system in force after ``change`` and checked at the design point (module docstring)."""
    method = check_method(method)
    new = after(system, old, change)
    hit = affected(system, old, new)
    d = discretise(design_system(system, new, states, change), Ts)
    verdicts = []
    for i in hit:
        verdicts.append(_verdict(method, d, i, noise, params, cache))
    return hit, tuple(verdicts), new


def _verdict(method, d: DiscreteSystem, i: int, noise: NoiseSpec, params: MethodParams,
             cache: ProblemCache | None) -> Verdict:
    name = d.system.agents[i].name
    one = discretise(System(agents=(d.system.agents[i],)), d.Ts)  # its own model: the PBH tests of this agent
    defects = model_defects(one, per_agent=True, whole=False)
    if defects:
        return Verdict(name, False, defects[0])
    if not method.certified or not method.link_certificates:
        return Verdict(name, True, "")
    cert = certificate_at_start(method, d, i, noise, params, cache)
    if feasible_at_start(cert):
        return Verdict(name, True, "", cert)
    eig = [e for e in (cert.lmi_min_eig if cert else ()) if np.isfinite(e)]
    worst = f", smallest eigenvalue {min(eig):.3g}" if eig else ""
    status = (cert.solver_status.rstrip(": ") if cert else "") or "no status"
    return Verdict(name, False, f"eq. 20 has no certified solution with the new neighbours (solver {status}{worst})",
                   cert)


def decide(change: Change, tick: int, problem: str | None, hit: tuple[int, ...] = (),
           verdicts: tuple[Verdict, ...] = (), old: Topology | None = None, new: Topology | None = None) -> Decision:
    """The decision rule: a bad request (``problem``) is refused as it stands; otherwise the change applies at
    ``tick`` only if every affected agent certified, else it is refused naming the first that did not."""
    if problem is not None:
        return Decision(change, tick, False, problem, topology=old)
    failed = [v for v in verdicts if not v.certified]
    if len(verdicts) != len(hit):
        return Decision(change, tick, False, f"{len(hit)} agents affected, {len(verdicts)} redesigned",
                        hit, verdicts, old)
    if failed:
        v = failed[0]
        return Decision(change, tick, False, f"agent {v.agent!r} cannot certify: {v.what}", hit, verdicts, old)
    names = ", ".join(repr(v.agent) for v in verdicts)
    return Decision(change, tick, True, f"every affected agent certified ({names})", hit, verdicts, new)


def request(method: str, system: System, topo: Topology, change: Change, tick: int, states: Array, Ts: float,
            noise: NoiseSpec, params: MethodParams, cache: ProblemCache | None = None) -> Decision:
    """A request from its check to its decision: what the launcher's side of a run does with one."""
    problem = request_problem(system, topo, change)
    if problem is not None:
        return decide(change, tick, problem, old=topo)
    hit, verdicts, new = redesign(method, system, topo, change, states, Ts, noise, params, cache)
    return decide(change, tick, None, hit, verdicts, topo, new)


def rebuild(old: LinkAgent | None, method: str, system: System, decision: Decision, i: int, Ts: float,
            noise: NoiseSpec, params: MethodParams, cache: ProblemCache | None = None) -> LinkAgent:
    """Agent ``i`` for the system in force after an accepted ``decision``: built as a node builds it, then
    continuing ``old`` (None: the joiner, which starts from its state as it joins with the run's ``sigma0``)."""
    assert decision.accepted and decision.topology is not None
    sys_f = in_force(system, decision.topology)
    ch = decision.change
    if old is None and ch.x0 is not None:
        agents = list(sys_f.agents)
        agents[i] = replace(agents[i], x0=np.asarray(ch.x0, dtype=float))
        sys_f = replace(sys_f, agents=tuple(agents))
    agent = link_agent(method, discretise(sys_f, Ts), i, noise, params, cache)
    if old is not None:
        agent.carry_from(old)
    return agent


class Replugging:
    """The run's topology as the reference loop (and the agent node, for its own agent) follows it: the
    schedule's changes decided at their ticks (:func:`request`, at the plant's true state) and, when
    accepted, the plant switched and the affected agents rebuilt (:func:`rebuild`)."""

    def __init__(self, method: str, system: System, scenario, params: MethodParams,
                 cache: ProblemCache | None = None) -> None:
        from ..plant.topology import initial, schedule

        self.method, self.system, self.params, self.cache = check_method(method), system, params, cache
        self.Ts, self.noise = scenario.Ts, scenario.noise
        self.topology = initial(system)
        self.changes = schedule(tuple(scenario.events), scenario.Ts)
        self.decisions: list[Decision] = []
        self._present: list[list[bool]] = []  # per tick, per agent
        if self.method.centralized and (self.changes or len(self.topology.present) < system.n_agents):
            raise ValueError("plug and play ([[event]], present = false) is for the distributed methods")

    def presence(self) -> Array | None:
        """Which agents were present at each tick so far, ``(T, N)``; None: every one throughout."""
        p = np.array(self._present, dtype=bool)
        return None if p.all() else p

    def discrete(self, full: DiscreteSystem, i: int) -> DiscreteSystem:
        """The discrete system agent ``i`` starts with (:func:`~rdlmpc.plant.topology.start_system`): ``full``
        when every coupling is in force at tick 0."""
        s = start_system(self.system, i)
        return full if s is self.system else discretise(s, self.Ts)

    def decide_at(self, k: int, states: Array) -> Decision | None:
        """The decision on the change scheduled at tick ``k`` (None: none), at the true state ``x(k)``."""
        change = self.changes.get(k)
        if change is None:
            return None
        d = request(self.method, self.system, self.topology, change, k, states, self.Ts, self.noise, self.params,
                    self.cache)
        self.decisions.append(d)
        return d

    def plant_tick(self, k: int, plant) -> Decision | None:
        """Tick ``k``'s change, if any, decided at ``plant``'s true state and, when accepted, applied to it (what
        the plant node does; the agents follow with :meth:`rebuilt`)."""
        d = self.decide_at(k, plant.x)
        if d is not None and d.accepted:
            assert d.topology is not None
            self.topology = d.topology
            joiner = self.system.index[d.change.agent] if d.change.kind == JOIN else None
            plant.switch(self.topology, joiner, d.change.x0)
        self._present.append([i in self.topology.present for i in range(self.system.n_agents)])
        return d

    def rebuilt(self, d: Decision, agents: list) -> list:
        """The agents after an accepted ``d``: the affected ones rebuilt (:meth:`rebuild_one`)."""
        out = list(agents)
        for i in d.affected:
            out[i] = self.rebuild_one(d, i, agents[i])
        return out

    def rebuild_one(self, d: Decision, i: int, agent: LinkAgent | None) -> LinkAgent:
        """Agent ``i`` after the accepted ``d``: the joiner built afresh, any other continuing ``agent``."""
        joiner = d.change.kind == JOIN and self.system.agents[i].name == d.change.agent
        return rebuild(None if joiner else agent, self.method, self.system, d, i, self.Ts, self.noise, self.params,
                       self.cache)

    def before_tick(self, k: int, plant, agents: list) -> list:
        """Tick ``k``'s change, if any, decided and applied to ``plant`` and ``agents`` (the reference loop)."""
        d = self.plant_tick(k, plant)
        return self.rebuilt(d, agents) if d is not None and d.accepted else agents

    def inputs(self, inputs: list) -> Array:
        """The stacked input for the plant: each agent's, zeros for an absent one (None)."""
        return np.concatenate([np.zeros(a.n_u) if v is None else v for a, v in zip(self.system.agents, inputs)])

    def live(self, agents: list) -> list:
        """``agents`` with None for those absent now."""
        return [a if i in self.topology.present else None for i, a in enumerate(agents)]


__all__ = ["Replugging", "Decision", "Verdict", "decide", "design_system", "rebuild", "redesign", "request"]
