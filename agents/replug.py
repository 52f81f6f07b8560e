"""Plug and play, the controllers' side: the agents' reports on a change of the topology, and the decision.

A change of the topology (:mod:`~rdlmpc.plant.topology`) goes in two phases (Riverso, Farina and
Ferrari-Trecate; Aboudonia et al. 2022):

* **Redesign** (:func:`report`): asked at tick ``k_r`` to apply at ``k_s = k_r +``
  :data:`~rdlmpc.plant.topology.CHANGE_LEAD`. Each reporter (:func:`~rdlmpc.plant.topology.reporters`) builds
  its agent for the system in force after the change (:func:`~rdlmpc.agents.build.link_agent`, as every node
  builds its agent) and solves its eq. 20 once, from *its own* data of tick ``k_r``: its estimate and error
  set, its neighbours' estimates (a new neighbour at its state as it joins, with the start's covariance; the
  joiner, which has heard nobody, designs at the start's data). The reporters are the agents whose
  (in-)neighbours change and the joiner (they redesign), and the agents that hear one of those (their model is
  the same, their neighbour's certified set is not). Each reports whether it certified (the eigenvalue check
  at the returned values, never the solver's status), the ``beta`` it certified with, ``lambda_max(Q)`` of its
  new certified set, and its *capacity*: the largest interaction bound it certified at (``beta``, or
  :data:`CAPACITY_FACTOR` times it when eq. 20 holds there too). Methods without an LMI (D-MPC, L1) redesign
  their controller only; what they must pass is each affected agent's PBH test.
* **Decision** (:func:`decide`, a pure function of the reports): the change applies at ``k_s`` only if every
  reporter reported, certified, and covers the certified sets of the redesigned agents it hears: ``beta_l +
  sum_j lambda_max(Q_j) <= capacity_l`` (docs/modelling.md, "The decision"); otherwise it is refused with one
  line naming the first agent that failed and what failed, and the run goes on with the topology it had.

Once applied, :func:`rebuild` gives each redesigned agent its controller and filter for the new system,
carrying over its own filter's state (:meth:`~rdlmpc.agents.agent.LinkAgent.carry_from`); the reference
loop and the agent node call the same functions, so a lockstep run stays equal to the reference bit for bit.

Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..plant.discrete import DiscreteSystem, agent_model, discretise
from ..plant.stabilisability import model_defects
from ..plant.system import System
from ..plant.topology import (
    CHANGE_LEAD,
    JOIN,
    Change,
    Topology,
    after,
    in_force,
    neighbours,
    reporters,
    request_problem,
    start_system,
)
from ..plant.uncertainty import NoiseSpec
from ..plant.validate import Array
from .agent import LinkAgent
from .base import LMICertificate, LocalObservation
from .build import link_agent
from .compiled import ProblemCache
from .feasibility import feasible_at_start
from .methods import MethodParams, check_method

#: The capacity probe: a reporter that certified at ``beta`` tries eq. 20 once more at this many times ``beta``
#: (one decade: room for a neighbour's new certified set of the size of the interaction it has now).
CAPACITY_FACTOR = 10.0


@dataclass(frozen=True)
class Verdict:
    """One reporter's answer: whether it certified, and what failed when not."""

    agent: str
    certified: bool
    what: str  #: one clause: what failed (empty when certified)
    certificate: LMICertificate | None = None  #: the solve at its data (RD-LMPC), as returned
    link: int = -1
    redesigned: bool = True  #: its neighbours change (or it joins); else it only checks its cover
    q_lmax: float = 0.0  #: lambda_max(Q) of its certified set: ||x_i||^2 <= q_lmax inside it
    beta: float = 0.0  #: the interaction bound it certified with
    capacity: float = math.inf  #: the largest interaction bound it certified at


@dataclass(frozen=True)
class ChangePlan:
    """Who reports on ``change`` asked of ``old``: the agents that redesign, those that check, and per
    reporter the redesigned agents it hears after the change (whose new certified sets it must cover)."""

    change: Change
    old: Topology
    new: Topology
    redesign: tuple[int, ...]
    check: tuple[int, ...]
    hears: dict[int, tuple[int, ...]] = field(default_factory=dict)
    names: dict[int, str] = field(default_factory=dict)  #: the reporters' names

    @property
    def reporters(self) -> tuple[int, ...]:
        return tuple(sorted((*self.redesign, *self.check)))


def plan_change(system: System, old: Topology, change: Change) -> ChangePlan:
    """The :class:`ChangePlan` of a change that passed :func:`~rdlmpc.plant.topology.request_problem`."""
    new = after(system, old, change)
    redesign, check = reporters(system, old, new)
    hit = set(redesign)
    hears = {i: tuple(sorted(neighbours(system, new, i) & hit)) for i in (*redesign, *check)}
    return ChangePlan(change, old, new, redesign, check, hears, {i: system.agents[i].name for i in hears})


@dataclass(frozen=True)
class Decision:
    """The outcome of a request: the change, the tick it applies at, accepted or refused and why."""

    change: Change
    tick: int
    accepted: bool
    reason: str  #: one line; for an accepted change which agents redesigned
    affected: tuple[int, ...] = ()  #: the agents that redesigned
    verdicts: tuple[Verdict, ...] = ()
    #: the topology in force from ``tick`` on (the old one when refused)
    topology: Topology | None = None
    checked: tuple[int, ...] = ()  #: the agents that checked their cover of the redesigned ones

    def line(self) -> str:
        head = "applied" if self.accepted else "refused"
        return f"{self.change.label()} at tick {self.tick}: {head}: {self.reason}"


def _built(
    method: str,
    system: System,
    new: Topology,
    change: Change,
    i: int,
    Ts: float,
    noise: NoiseSpec,
    params: MethodParams,
    cache: ProblemCache | None,
) -> LinkAgent:
    """Agent ``i`` built for the system in force under ``new``, the joiner at its state as it joins."""
    sys_f = in_force(system, new)
    if change.kind == JOIN and change.x0 is not None:
        agents = list(sys_f.agents)
        j = system.index[change.agent]
        agents[j] = replace(agents[j], x0=np.asarray(change.x0, dtype=float))
        sys_f = replace(sys_f, agents=tuple(agents))
    return link_agent(method, _discrete_for(sys_f, i, Ts, params), i, noise, params, cache)


def _discrete_for(system: System, i: int, Ts: float, params: MethodParams) -> DiscreteSystem:
    """``system`` discretised for agent ``i``'s controller and filter, which read only its own models: the
    others' are left out (a report of N agents would otherwise hold N - 1 useless ZOHs per vertex), except with
    cooperative iterations, whose neighbourhood reads every nominal model."""
    if params.rd_lmpc.iterations > 1:
        return discretise(system, Ts)
    a = system.agents[i]
    nominal = agent_model(system, i, Ts)
    verts = tuple(agent_model(system, i, Ts, np.eye(a.n_vertices)[v]) for v in range(a.n_vertices))
    n = system.n_agents
    return DiscreteSystem(
        system=system,
        Ts=float(Ts),
        nominal=tuple(nominal if j == i else None for j in range(n)),
        vertices=tuple(verts if j == i else () for j in range(n)),
    )


def adapted(obs: LocalObservation, old_neighbours: tuple[int, ...], fresh: LinkAgent) -> LocalObservation:
    """``obs`` (an agent's data of a tick) for ``fresh``'s neighbours: a neighbour it had keeps its blocks, a new
    one has the blocks of ``fresh``'s start (its state as it joins, the start's covariance, no plan)."""
    start = fresh.initial_observation()
    dims = {j: fresh.system.agents[j].n_x for j in (*old_neighbours, *fresh.neighbours)}
    at, old_at = 0, {}
    for b, j in enumerate(old_neighbours):
        old_at[j] = (b, at)
        at += dims[j]
    z, plans, qs, covs, sets = [], [], [], [], []
    new_at = 0
    for b, j in enumerate(fresh.neighbours):
        if j in old_at:
            ob, oa = old_at[j]
            z.append(obs.z_hat[oa : oa + dims[j]])
            src, sb = obs, ob
        else:
            z.append(start.z_hat[new_at : new_at + dims[j]])
            src, sb = start, b
        plans.append(src.neighbour_plans[sb])
        qs.append(src.neighbour_q_lmax[sb])
        covs.append(src.z_cov[sb] if src.z_cov else np.zeros((dims[j], dims[j])))
        sets.append(src.z_set[sb] if src.z_set else np.zeros((dims[j], dims[j])))
        new_at += dims[j]
    return replace(
        obs,
        z_hat=np.concatenate(z or [np.zeros(0)]),
        neighbour_plans=tuple(plans),
        neighbour_q_lmax=tuple(qs),
        z_cov=tuple(covs),
        z_set=tuple(sets),
    )


def report(
    method: str,
    system: System,
    plan: ChangePlan,
    i: int,
    obs: LocalObservation | None,
    old_neighbours: tuple[int, ...],
    Ts: float,
    noise: NoiseSpec,
    params: MethodParams,
    cache: ProblemCache | None = None,
) -> tuple[Verdict, LinkAgent]:
    """Reporter ``i``'s :class:`Verdict` on ``plan`` from its data ``obs`` of the asking tick (its
    :attr:`~rdlmpc.agents.agent.LinkAgent.last_observation`, with the neighbours ``old_neighbours`` it had
    then; None for the joiner: the start's data), and the agent it designed: a redesigned agent continues in it
    when the change applies (:meth:`Replugging.rebuild_one`), its controller starting from this solution (the
    first step after the change then tries its ``alpha beta`` first, or re-checks it with ``lmi_reuse``, rather
    than solving the whole grid at the tick)."""
    method = check_method(method)
    fresh = _built(method, system, plan.new, plan.change, i, Ts, noise, params, cache)
    return _verdict(method, system, plan, i, obs, old_neighbours, fresh, Ts), fresh


def _verdict(
    method,
    system: System,
    plan: ChangePlan,
    i: int,
    obs: LocalObservation | None,
    old_neighbours: tuple[int, ...],
    fresh: LinkAgent,
    Ts: float,
) -> Verdict:
    name = system.agents[i].name
    redesigned = i in plan.redesign
    one = discretise(System(agents=(fresh.system.agents[i],)), Ts)  # its own model: the PBH tests of this agent
    defects = model_defects(one, per_agent=True, whole=False) if redesigned else []
    if defects:
        return Verdict(name, False, defects[0], link=i, redesigned=redesigned)
    if not method.certified or not method.link_certificates:
        return Verdict(name, True, "", link=i, redesigned=redesigned)
    data = fresh.initial_observation() if obs is None else adapted(obs, old_neighbours, fresh)
    cert = fresh.controller.step(data).certificate
    if not feasible_at_start(cert):
        eig = [e for e in (cert.lmi_min_eig if cert else ()) if np.isfinite(e)]
        worst = f", smallest eigenvalue {min(eig):.3g}" if eig else ""
        status = (cert.solver_status.rstrip(": ") if cert else "") or "no status"
        what = "with the new neighbours" if redesigned else "at its data"
        return Verdict(
            name,
            False,
            f"eq. 20 has no certified solution {what} (solver {status}{worst})",
            cert,
            link=i,
            redesigned=redesigned,
        )
    assert cert is not None
    q = float(np.linalg.eigvalsh(np.asarray(cert.Q)).max())
    capacity = cert.beta
    if plan.hears.get(i):  # it must cover a redesigned neighbour's new set: how much bound can it certify at?
        E, _ = fresh.controller.error_bounds(data)
        probe = fresh.controller.lmi.solve_with_headroom(
            np.asarray(data.x_hat), cert.alpha * cert.beta, CAPACITY_FACTOR * cert.beta, 1.0, E
        )
        if probe.ok:
            capacity = CAPACITY_FACTOR * cert.beta
    return Verdict(name, True, "", cert, link=i, redesigned=redesigned, q_lmax=q, beta=cert.beta, capacity=capacity)


def decide(
    change: Change, tick: int, problem: str | None, plan: ChangePlan | None = None, verdicts: tuple[Verdict, ...] = ()
) -> Decision:
    """The decision rule (module docstring): a bad request (``problem``) is refused as it stands; otherwise the
    change applies at ``tick`` only if every reporter of ``plan`` reported, certified and covers the redesigned
    agents it hears, else it is refused naming the first that did not."""
    if problem is not None or plan is None:
        return Decision(change, tick, False, problem or "no plan", topology=plan.old if plan else None)
    refuse = lambda why: Decision(change, tick, False, why, plan.redesign, verdicts, plan.old, plan.check)  # noqa: E731
    by = {v.link: v for v in verdicts}
    names = [v.agent for v in verdicts]
    for i in plan.reporters:
        if i not in by:
            who = repr(plan.names[i]) if i in plan.names else f"#{i}"
            return refuse(f"agent {who} did not report by tick {tick}")
    if len(set(names)) != len(names) or set(by) != set(plan.reporters):
        return refuse(f"reports from links {sorted(by)}, expected {list(plan.reporters)}")
    for i in plan.reporters:
        if not by[i].certified:
            return refuse(f"agent {by[i].agent!r} cannot certify: {by[i].what}")
    for i in plan.reporters:
        v = by[i]
        need = v.beta + sum(by[j].q_lmax for j in plan.hears.get(i, ()))
        if plan.hears.get(i) and not need <= v.capacity:
            whose = ", ".join(repr(by[j].agent) for j in plan.hears[i])
            return refuse(
                f"agent {v.agent!r} cannot cover the new certified set of {whose}: it needs an "
                f"interaction bound of {need:.3g}, it certifies up to {v.capacity:.3g}"
            )
    who = ", ".join(repr(by[i].agent) for i in plan.redesign)
    return Decision(
        change, tick, True, f"every affected agent certified ({who})", plan.redesign, verdicts, plan.new, plan.check
    )


def rebuild(
    old: LinkAgent | None,
    method: str,
    system: System,
    decision: Decision,
    i: int,
    Ts: float,
    noise: NoiseSpec,
    params: MethodParams,
    cache: ProblemCache | None = None,
) -> LinkAgent:
    """Agent ``i`` for the system in force after an accepted ``decision``: built as a node builds it, then
    continuing ``old`` (None: the joiner, which starts from its state as it joins with the run's ``sigma0``)."""
    assert decision.accepted and decision.topology is not None
    agent = _built(method, system, decision.topology, decision.change, i, Ts, noise, params, cache)
    if old is not None:
        agent.carry_from(old)
    return agent


def decide_in_process(
    method: str,
    system: System,
    topo: Topology,
    change: Change,
    tick: int,
    agents: list,
    Ts: float,
    noise: NoiseSpec,
    params: MethodParams,
    cache: ProblemCache | None = None,
) -> tuple[Decision, dict[int, LinkAgent]]:
    """A change decided with every report made in this process from ``agents`` (None: absent) at their last
    tick: what the reference loop does, and what the nodes do between them. Also the agents the redesigned
    reporters designed (:func:`report`)."""
    problem = request_problem(system, topo, change)
    if problem is not None:
        return decide(change, tick, problem), {}
    plan = plan_change(system, topo, change)
    verdicts, designed = [], {}
    for i in plan.reporters:
        a = agents[i]
        obs = a.last_observation if a is not None else None
        v, fresh = report(method, system, plan, i, obs, a.neighbours if a is not None else (), Ts, noise, params, cache)
        verdicts.append(v)
        if i in plan.redesign:
            designed[i] = fresh
    return decide(change, tick, None, plan, tuple(verdicts)), designed


def change_designs(system: System, events, Ts: float) -> list[tuple[System, int]]:
    """``(system in force, agent)`` for each shape a run's changes may make its reporters design: along the
    schedule (``events``, each as if accepted) and, from every topology on the way, each single join or leave a
    request from outside could ask. What the launcher compiles before the run, so that a report finds its problems
    compiled (one of each agent shape: its states, inputs, outputs, vertices and neighbours' states)."""
    from ..plant.topology import initial, schedule

    topo, topologies = initial(system), []
    for _, change in sorted(schedule(tuple(events), Ts).items()):
        topologies.append(topo)
        if request_problem(system, topo, change) is None:
            topo = after(system, topo, change)
    topologies.append(topo)
    seen, out = set(), []
    for topo in topologies:
        for a in system.agents:
            kind = "leave" if system.index[a.name] in topo.present else "join"
            change = Change(kind, a.name)
            if request_problem(system, topo, change) is not None:
                continue
            plan = plan_change(system, topo, change)
            for i in plan.reporters:
                b = system.agents[i]
                shape = (
                    b.n_x,
                    b.n_u,
                    b.n_y,
                    b.n_vertices,
                    tuple(
                        (system.agents[j].n_x, system.agents[j].n_vertices)
                        for j in sorted(neighbours(system, plan.new, i))
                    ),
                )
                if shape not in seen:
                    seen.add(shape)
                    out.append((in_force(system, plan.new), i))
    return out


class Replugging:
    """The run's topology as the reference loop (and each node, for its part) follows it: each scheduled change
    asked :data:`~rdlmpc.plant.topology.CHANGE_LEAD` ticks before its tick, decided on the reports of the
    agents' data of the asking tick and, when accepted, the plant switched and the redesigned agents rebuilt
    (:func:`rebuild`) at its tick."""

    def __init__(
        self, method: str, system: System, scenario, params: MethodParams, cache: ProblemCache | None = None
    ) -> None:
        from ..plant.topology import initial, schedule

        self.method, self.system, self.params, self.cache = check_method(method), system, params, cache
        self.Ts, self.noise = scenario.Ts, scenario.noise
        self.topology = initial(system)
        self.changes = schedule(tuple(scenario.events), scenario.Ts)
        self.decisions: list[Decision] = []
        self.decided: dict[int, Decision] = {}  #: by the tick each applies at
        #: ``(tick, link)``: the agent a redesigned reporter designed for the change of that tick (:func:`report`)
        self.designed: dict[tuple[int, int], LinkAgent] = {}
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

    def apply(self, d: Decision, plant) -> None:
        """Switch ``plant`` to an accepted ``d`` at its tick."""
        assert d.accepted and d.topology is not None
        self.topology = d.topology
        joiner = self.system.index[d.change.agent] if d.change.kind == JOIN else None
        plant.switch(self.topology, joiner, d.change.x0)

    def mark(self) -> None:
        """Record which agents are present at the tick about to run."""
        self._present.append([i in self.topology.present for i in range(self.system.n_agents)])

    def rebuilt(self, d: Decision, agents: list) -> list:
        """The agents after an accepted ``d``: the redesigned ones rebuilt (:meth:`rebuild_one`)."""
        out = list(agents)
        for i in d.affected:
            out[i] = self.rebuild_one(d, i, agents[i])
        return out

    def rebuild_one(self, d: Decision, i: int, agent: LinkAgent | None) -> LinkAgent:
        """Agent ``i`` after the accepted ``d``: the one it designed for its report (:attr:`designed`; else built
        afresh), the joiner as it is, any other continuing ``agent``."""
        joiner = d.change.kind == JOIN and self.system.agents[i].name == d.change.agent
        fresh = self.designed.pop((d.tick, i), None)
        if fresh is None:
            return rebuild(
                None if joiner else agent, self.method, self.system, d, i, self.Ts, self.noise, self.params, self.cache
            )
        if not joiner and agent is not None:
            fresh.carry_from(agent)
        return fresh

    def before_tick(self, k: int, plant, agents: list) -> list:
        """The reference loop at the start of tick ``k``: the change asked at ``k - 1`` decided on the agents' data
        of that tick, and the change of tick ``k``, if accepted, applied to ``plant`` and ``agents``."""
        change = self.changes.get(k - 1 + CHANGE_LEAD)
        if change is not None:
            d, designed = decide_in_process(
                self.method,
                self.system,
                self.topology,
                change,
                k - 1 + CHANGE_LEAD,
                self.live(agents),
                self.Ts,
                self.noise,
                self.params,
                self.cache,
            )
            self.designed.update({(d.tick, i): a for i, a in designed.items()})
            self.decisions.append(d)
            self.decided[d.tick] = d
        d = self.decided.get(k)
        if d is not None and d.accepted:
            self.apply(d, plant)
            agents = self.rebuilt(d, agents)
        self.mark()
        return agents

    def inputs(self, inputs: list) -> Array:
        """The stacked input for the plant: each agent's, zeros for an absent one (None)."""
        return np.concatenate([np.zeros(a.n_u) if v is None else v for a, v in zip(self.system.agents, inputs)])

    def live(self, agents: list) -> list:
        """``agents`` with None for those absent now."""
        return [a if i in self.topology.present else None for i, a in enumerate(agents)]


__all__ = [
    "CAPACITY_FACTOR",
    "ChangePlan",
    "change_designs",
    "Decision",
    "Replugging",
    "Verdict",
    "adapted",
    "decide",
    "decide_in_process",
    "plan_change",
    "rebuild",
    "report",
]
