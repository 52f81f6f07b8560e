"""Admission of a real-time run: can this machine keep the period?

Before a real-time run the launcher estimates the CPU one tick needs and compares it with what
the machine's cores give per tick (:func:`admit`):

* the controllers' maths, measured here: a few agents of the system (the first, a middle one,
  the last: a generator's agents share their shapes) are built exactly as the nodes build
  them (compiled problems from the disk cache), warmed up, and stepped :data:`PROBE_TICKS`
  times with their neighbours heard as at the start of a run, each step a whole tick's work:
  with cooperative iterations (``rd_lmpc.iterations = p``) the first plan and the ``p - 1`` iterates; their median
  CPU time per step
  (``time.process_time``) times the number of agents (C-MPC: its one step);
* plus what a tick costs besides the maths, per agent (its messages, its share of the
  recorder's and the router's work) and per run (the plant): :data:`OVERHEAD_PER_AGENT_S`
  and :data:`OVERHEAD_PER_TICK_S`, from ``benchmarks/runtime.py --cpu`` (docs/performance.md),
  and per ``Plan`` message of the iterations :data:`OVERHEAD_PER_PLAN_S`;
* the plan exchanges' waits (:data:`PLAN_EXCHANGE_S` each): an agent cannot start iterate ``q``
  before its neighbours' iterate ``q - 1`` has reached it, so they add wall time to the tick
  that no spare core recovers;
* with scheduled decisions (``run.decide_every = d``) an agent decides on one tick in ``d`` and only
  filters on the others: its maths per tick is its filter's (probed too: a tick off the schedule,
  :meth:`~rdlmpc.agents.agent.LinkAgent.coast`) plus ``1 / d`` of the rest; its messaging is taken
  as it is (an estimate every tick; the input and certificate it no longer sends on the others make
  the model a little pessimistic).

The tick's wall time is then at least the CPU need spread over the cores (and never less than one
agent's whole step, which runs on one core), plus the waits (:func:`estimate`), against
``Ts x`` :data:`UTILISATION`; with one plan per sample that is the CPU need against
``cores x Ts x`` :data:`UTILISATION`, as before. When the estimate exceeds it the launcher prints
one warning with the figures and how to spread the agents over machines, and the smallest
``run.decide_every`` that would fit by this model when the config allows one (the run's config
is never changed for it); with ``--strict-realtime`` it refuses the run instead. Lockstep runs need no admission:
they take
as long as they take.

Whatever the mode, a run is first checked for what no machine can fix (:func:`preflight`, docs/modelling.md,
"Refusals before the run"): every agent stabilisable and detectable at every vertex, and the method's LMI
certified at the initial estimate. ``rdlmpc run``, ``rdlmpc compare`` and the Python API's ``run`` pass
through :func:`~rdlmpc.launch.run.launch`, ``rdlmpc simulate`` and the API's ``simulate`` through their own
call; each calls it before anything starts, and a failure is a :class:`Refused` (a ConfigError: one line,
the CLI's exit code for a wrong config).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from ..agents.agent import start_estimate
from ..agents.build import central_agent, link_agent
from ..agents.compiled import ProblemCache
from ..agents.feasibility import check_cmpc, check_rdlmpc
from ..agents.methods import DISTRIBUTED, Method, iterations_of
from ..plant.discrete import discretise
from ..plant.stabilisability import model_defects
from ..plant.topology import in_force, initial
from ..plant.validate import ConfigError
from ..protocol.config import RunConfig

__all__ = [
    "PROBE_TICKS",
    "OVERHEAD_PER_AGENT_S",
    "OVERHEAD_PER_PLAN_S",
    "OVERHEAD_PER_TICK_S",
    "PLAN_EXCHANGE_S",
    "UTILISATION",
    "Admission",
    "Refused",
    "admit",
    "check_memory",
    "cores_available",
    "estimate",
    "preflight",
    "run_memory_mb",
]

PROBE_TICKS = 6
#: CPU seconds per agent per tick outside its controller: its transport, messages and threads, and its
#: share of the plant's, the recorder's and the router's: set where the real-time runs of
#: ``benchmarks/runtime.py`` put it by this model's arithmetic (docs/performance.md, "Admission's model").
OVERHEAD_PER_AGENT_S = 1.1e-3
#: messages an agent sends per tick with one plan per sample (estimate and control; the certificate only when
#: its gains change): what :data:`OVERHEAD_PER_AGENT_S` was measured with.
MESSAGES_PER_AGENT = 2
#: CPU seconds of one more message per agent and tick (a cooperative iterate's ``Plan``: sent, received by
#: its neighbours, recorded, routed): :data:`OVERHEAD_PER_AGENT_S`'s share of one of its messages. A model, not
#: a measurement at p > 1: a Plan is smaller than a certificate and larger than an estimate.
OVERHEAD_PER_PLAN_S = OVERHEAD_PER_AGENT_S / MESSAGES_PER_AGENT
#: wall seconds one plan exchange adds to a tick (a message hop through the router, then the neighbours'
#: decoding, ``docs/performance.md``, "Admission's model").
PLAN_EXCHANGE_S = 2.0e-3
#: CPU seconds per tick of the plant and of the recorder's fixed work.
OVERHEAD_PER_TICK_S = 2.0e-3
#: the share of the cores a real-time run may plan to use (the rest absorbs jitter and the OS)
UTILISATION = 0.8


@dataclass(frozen=True)
class Admission:
    """The estimate for one real-time run (seconds of CPU per tick)."""

    n_agents: int
    maths_per_agent_s: float  #: median CPU of one controller's whole tick, every iterate (C-MPC: the central step)
    need_s: float  #: estimated CPU per tick, all processes
    budget_s: float  #: ``cores x Ts x UTILISATION``
    cores: int
    Ts: float
    plans_per_tick: int = 0  #: ``Plan`` messages per agent and tick (``rd_lmpc.iterations - 1``)
    wall_s: float = 0.0  #: estimated wall time of a tick: the need over the cores (or one step), plus the waits
    decide_every: int = 1  #: ``run.decide_every`` of the estimate
    #: one agent's maths per tick at that schedule: its filter and ``1 / decide_every`` of the rest
    maths_per_tick_s: float | None = None
    #: the smallest ``run.decide_every`` above the run's that would fit by this model (None: none the config allows)
    fits_every: int | None = None
    #: the largest ``run.decide_every`` the config allows (1: it allows no schedule)
    max_every: int = 1

    @property
    def ok(self) -> bool:
        return self.wall_s <= self.Ts * UTILISATION

    def message(self) -> str:
        """One line: the figures, and what to do."""
        plans = ""
        if self.plans_per_tick:
            plans = (
                f", {self.plans_per_tick} plan exchange(s) per tick: {self.plans_per_tick} x "
                f"{PLAN_EXCHANGE_S * 1e3:.1f} ms waits and {OVERHEAD_PER_PLAN_S * 1e3:.2f} ms messaging per plan"
            )
        return (
            f"real time: this run needs about {self.need_s * 1e3:.0f} ms of CPU per {self.Ts * 1e3:.0f} ms tick "
            f"({self.n_agents} agents x ({self._maths() * 1e3:.2f} ms maths + "
            f"{OVERHEAD_PER_AGENT_S * 1e3:.1f} ms messaging) + {OVERHEAD_PER_TICK_S * 1e3:.1f} ms{plans}), "
            f"about {self.wall_s * 1e3:.0f} ms of wall time on {self.cores} core(s), more than the "
            f"{self.Ts * UTILISATION * 1e3:.0f} ms a tick gives at {UTILISATION:.0%}; expect missed inputs. "
            "Spread the agents over machines (rdlmpc router --host <address>, then start agents there with "
            "rdlmpc agent --connect tcp/<address>:<port>; docs/reliability.md), raise run.Ts, "
            + self._schedule_hint()
            + "or use lockstep"
            + self._no_schedule_note()
        )

    def _no_schedule_note(self) -> str:
        if self.fits_every is not None or self.max_every <= self.decide_every:
            return ""
        return (
            f". Deciding less often would not fit: no run.decide_every up to {self.max_every} (its plans' limit) "
            "does by this estimate, the messaging and the filter costing the same every tick"
        )

    def _maths(self) -> float:
        """One agent's maths per tick as the message states it (its whole step when it decides every tick)."""
        return self.maths_per_agent_s if self.maths_per_tick_s is None else self.maths_per_tick_s

    def _schedule_hint(self) -> str:
        every = f" (now {self.decide_every})" if self.decide_every > 1 else ""
        if self.fits_every is None:
            return ""
        return (
            f"decide less often: run.decide_every = {self.fits_every}{every} fits by this estimate (set "
            "decide_every in the config's [run] table; docs/reliability.md, 'Scheduled decisions'), "
        )


def cores_available() -> int:
    """Cores this process may run on (its affinity; a container's CPU set)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def estimate(
    n_agents: int,
    maths_per_agent_s: float,
    Ts: float,
    cores: int,
    central: bool = False,
    plans_per_tick: int = 0,
    *,
    decide_every: int = 1,
    filter_per_agent_s: float = 0.0,
    max_every: int = 1,
) -> Admission:
    """The arithmetic of the module docstring (pure). ``maths_per_agent_s`` is one agent's whole tick, all
    ``plans_per_tick + 1`` plans; ``plans_per_tick`` also adds the plans' messaging and the exchanges' waits.
    ``filter_per_agent_s``: one agent's tick off its schedule (its filter), the part of its maths that
    ``decide_every`` does not divide; ``max_every``: the largest ``decide_every`` the config allows, searched
    for the smallest that fits when this one does not (:attr:`Admission.fits_every`)."""
    a = _estimate_at(n_agents, maths_per_agent_s, Ts, cores, central, plans_per_tick, decide_every, filter_per_agent_s)
    a = replace(a, max_every=max_every)
    if a.ok:
        return a
    fits = next(
        (
            d
            for d in range(decide_every + 1, max_every + 1)
            if _estimate_at(n_agents, maths_per_agent_s, Ts, cores, central, plans_per_tick, d, filter_per_agent_s).ok
        ),
        None,
    )
    return replace(a, fits_every=fits)


def _estimate_at(
    n_agents: int,
    maths_per_agent_s: float,
    Ts: float,
    cores: int,
    central: bool,
    plans_per_tick: int,
    every: int,
    filter_s: float,
) -> Admission:
    """:func:`estimate` at one ``decide_every``."""
    filter_s = min(filter_s, maths_per_agent_s)  # a decision tick runs the filter too
    per_agent = filter_s + (maths_per_agent_s - filter_s) / every
    maths = maths_per_agent_s if central else n_agents * per_agent
    need = maths + n_agents * (OVERHEAD_PER_AGENT_S + plans_per_tick * OVERHEAD_PER_PLAN_S) + OVERHEAD_PER_TICK_S
    # a decision is one agent's whole step, on one core within its tick, however rare
    wall = max(need / cores, maths_per_agent_s) + plans_per_tick * PLAN_EXCHANGE_S
    return Admission(
        n_agents=n_agents,
        maths_per_agent_s=maths_per_agent_s,
        need_s=need,
        budget_s=cores * Ts * UTILISATION,
        cores=cores,
        Ts=Ts,
        plans_per_tick=plans_per_tick,
        wall_s=wall,
        decide_every=every,
        maths_per_tick_s=None if every == 1 else per_agent,
    )


def _probe(cfg: RunConfig, cache: ProblemCache | None) -> tuple[float, float]:
    """Median CPU seconds of one controller's whole tick (module docstring): with cooperative iterations the
    first plan and every iterate; the neighbours heard as at the start of a run. And of a tick off its
    decision schedule (the filter only; 0 for C-MPC, which has no schedule)."""
    system = cfg.system_spec
    dsys = discretise(system, cfg.run.Ts)
    steps: list[float] = []
    if cfg.run.method not in DISTRIBUTED:
        central = central_agent(dsys, cfg.noise, cfg.method_params)
        central.warm_up()
        y = system.output_matrix() @ system.x0_vector()
        for k in range(PROBE_TICKS):
            t0 = time.process_time()
            central.decide(k, y)
            steps.append(time.process_time() - t0)
        return float(np.median(steps)), 0.0
    N = system.n_agents
    filters: list[float] = []
    p = iterations_of(cfg.run.method, cfg.method_params)
    for i in sorted({0, N // 2, N - 1}):
        agent = link_agent(cfg.run.method, dsys, i, cfg.noise, cfg.method_params, cache)
        agent.warm_up()
        a = system.agents[i]
        y = a.C @ a.x0
        for k in range(PROBE_TICKS):
            # the neighbours heard as at the start of a run: every probe tick sees the data of a run that
            # keeps its state, as one in steady state does. Left unheard, each would be the agent's own
            # prediction of a silent peer, whose growing variance has eq. 20 solved again at every probe
            # tick: ten times a run's step (docs/performance.md)
            heard = {j: start_estimate(system, j, k, cfg.estimator.sigma0) for j in agent.neighbours}
            t0 = time.process_time()
            agent.measure(k, y)
            agent.propose(heard)
            for q in range(1, p):
                agent.iterate(q, {})  # an iterate's QP, on the neighbours' last plans
            agent.commit()
            steps.append(time.process_time() - t0)
        for k in range(PROBE_TICKS, 2 * PROBE_TICKS):  # ticks off the schedule: from the plans just made
            heard = {j: start_estimate(system, j, k, cfg.estimator.sigma0) for j in agent.neighbours}
            t0 = time.process_time()
            agent.measure(k, y)
            agent.coast(heard)
            filters.append(time.process_time() - t0)
    return float(np.median(steps)), float(np.median(filters))


def admit(
    cfg: RunConfig, cache: ProblemCache | None = None, cores: int | None = None, agents: int | None = None
) -> Admission:
    """Measure (:func:`_probe`) and estimate a real-time run of ``cfg``; when it does not fit, the smallest
    ``run.decide_every`` the config allows that would (:attr:`Admission.fits_every`). ``agents``: the controllers
    this machine runs (default all: one machine; a host of ``rdlmpc run --hosts``, its own)."""
    maths, filter_s = _probe(cfg, cache)
    limit = 1 if cfg.schedule_problem(2) else cfg.plan_rows + 1
    return estimate(
        cfg.n_agents if agents is None else agents,
        maths,
        cfg.run.Ts,
        cores or cores_available(),
        central=cfg.run.method not in DISTRIBUTED,
        plans_per_tick=cfg.plans_per_tick,
        decide_every=cfg.run.decide_every,
        filter_per_agent_s=filter_s,
        max_every=limit,
    )


#: C-MPC's KBM LMI is checked at the initial state when the whole system has at most this many vertices
#: (KBM's example: 2, the paper's chain: 8): building the central controller (cvxpy, one block per
#: vertex) takes about a second there and tens of seconds at 64 (the platoon), paid again by the node.
#: Past it the PBH tests alone run before a C-MPC run, and the node's first solve says the rest.
CMPC_CHECK_VERTICES = 16
#: Failures named in full in a refusal's one line (the others are counted).
REFUSAL_SHOWN = 2


class Refused(ConfigError):
    """A run refused before it starts (:func:`preflight`); ``reasons``: every failure found, one sentence each."""

    def __init__(self, reasons: list[str]) -> None:
        self.reasons = tuple(reasons)
        shown, rest = reasons[:REFUSAL_SHOWN], len(reasons) - REFUSAL_SHOWN
        more = f" (and {rest} more)" if rest > 0 else ""
        super().__init__(f"refused before the run: {'; '.join(shown)}{more}; run.preflight = false runs it anyway")


#: Configs that passed :func:`preflight` in this process, by what the checks read (``compare`` launches one
#: config for many seeds: the checks do not depend on the seed, the duration or the pacing).
_PASSED: set[str] = set()


#: Memory of one node process [MB]: an agent ready to run (README, "Footprint"); the plant and the recorder
#: are taken at the same size before their buffers.
NODE_PROCESS_MB = 85.0
#: Recorded bytes per agent and tick, views included (docs/reliability.md, "Oversized input": a 60 s lockstep
#: paper run's file); the recorder keeps at most VIEW_BUDGET of them for its views.
RECORDED_BYTES_PER_AGENT_TICK = 2.2e3
#: Copies of the plant's per-tick buffers alive at once while they are realised (draws, repeat, slice).
PLANT_BUFFER_COPIES = 3
_MB = 1024 * 1024


def run_memory_mb(cfg: RunConfig, processes: int | None = None) -> dict[str, float]:
    """What a run of ``cfg`` needs in memory [MB], by part: the plant's buffers (``T x`` the weights,
    process noise and measurement noise, float64), the recorder's views (what it keeps for them, up to
    its budget) and the node processes (``processes``: the plant, the recorder and one per agent unless
    given)."""
    from ..protocol.mcaplog import VIEW_BUDGET

    system, T = cfg.system_spec, cfg.scenario.n_ticks
    per_tick = sum(a.n_vertices + a.n_x + a.n_y for a in system.agents)
    n_proc = processes if processes is not None else system.n_agents + 2
    return {
        "plant buffers": PLANT_BUFFER_COPIES * 8.0 * T * per_tick / _MB,
        "recorder": min(VIEW_BUDGET, RECORDED_BYTES_PER_AGENT_TICK * T * system.n_agents) / _MB,
        "node processes": n_proc * NODE_PROCESS_MB,
    }


def physical_memory_mb() -> float:
    """This machine's physical memory [MB] (inf where the OS does not say)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / _MB
    except (ValueError, OSError, AttributeError):
        return float("inf")


def check_memory(cfg: RunConfig, processes: int | None = None) -> None:
    """Refuse (a ConfigError: exit 2, whatever ``run.preflight`` says) a run whose memory (:func:`run_memory_mb`)
    is over ``limits.memory`` (0: the machine's physical memory), in one line naming the figure, its parts and
    the limit."""
    need = run_memory_mb(cfg, processes)
    total = sum(need.values())
    limit = cfg.limits.memory or physical_memory_mb()
    if total > limit:
        parts = ", ".join(f"{k} {v:,.0f}" for k, v in need.items())
        raise ConfigError(
            f"memory: the run needs about {total:,.0f} MB ({parts}), over the limit of {limit:,.0f} MB"
            + (" (this machine's memory)" if not cfg.limits.memory else "")
            + " (raise it on purpose with [limits] memory = ...)"
        )


def _preflight_key(cfg: RunConfig) -> str:
    d = cfg.to_dict()
    d["run"] = {k: v for k, v in d.get("run", {}).items() if k not in ("seed", "duration", "mode")}
    return json.dumps(d, sort_keys=True, default=str)


def preflight(cfg: RunConfig, cache: ProblemCache | None = None) -> None:
    """Refuse ``cfg`` (:class:`Refused`) when a check of docs/modelling.md, "Refusals before the run", fails;
    nothing with ``run.preflight = false``.

    The PBH tests (:func:`~rdlmpc.plant.stabilisability.model_defects`) per agent for the distributed methods
    (each agent's controller and filter act on its own model) and on the coupled system for every method; then,
    when those pass, eq. 20 at each agent's initial estimate for rd-lmpc and KBM's LMI at the initial state for
    c-mpc (up to :data:`CMPC_CHECK_VERTICES` vertices; :mod:`~rdlmpc.agents.feasibility`), the controllers built
    as the nodes build them. ``cache``: where
    the compiled problems are found or put (the launcher's disk cache: its fill then finds them).
    """
    check_memory(cfg)  # whatever run.preflight says: a size, not a model check
    if not cfg.run.preflight:
        return
    key = _preflight_key(cfg)
    if key in _PASSED:
        return
    # the system in force at the start: a change of the topology is checked when it is asked (agents/replug.py)
    system = cfg.system_spec
    dsys = discretise(in_force(system, initial(system)), cfg.run.Ts)
    method = cfg.run.method
    reasons = model_defects(dsys, per_agent=method in DISTRIBUTED)
    if not reasons and method is Method.RD_LMPC:
        reasons = [
            r.message()
            for r in check_rdlmpc(dsys, cfg.noise, cfg.method_params, cache if cache is not None else ProblemCache())
        ]
    elif not reasons and method is Method.C_MPC and dsys.system.n_whole_vertices <= CMPC_CHECK_VERTICES:
        c = check_cmpc(dsys, cfg.noise, cfg.method_params)
        reasons = [c.message()] if c is not None else []
    if reasons:
        raise Refused(reasons)
    _PASSED.add(key)
