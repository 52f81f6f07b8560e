"""The closed loop in one process: plant, agents and controllers stepping in lockstep.

This is the reference the multi-process runtime must reproduce exactly (same seed, same
order of operations per agent), and what the unit tests and benchmarks drive. It is not the
product's main job: ``rdlmpc run`` runs every agent as its own process over Zenoh.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..plant.discrete import discretise
from ..plant.plant import Scenario, SystemPlant
from ..plant.policy import decides_at
from ..plant.system import System
from ..plant.validate import Array
from .base import LMICertificate
from .build import central_agent, link_agent
from .compiled import ProblemCache
from .methods import MethodParams, certifies_inputs, check_method, iterations_of
from .rdlmpc_params import RDLMPCParams
from .replug import Decision, Replugging
from .verdict import INSIDE_TOL, RunCounts, Verdict, input_counted, inside_set, judge


@dataclass
class Trajectory:
    """A closed-loop run.

    ``t`` ``(T + 1,)`` [s], true states ``x`` ``(T + 1, n_states)``, applied inputs ``u``
    ``(T, n_inputs)``, uncertainty weights ``weights`` ``(T, W)``, measurements ``y``
    ``(T, n_outputs)``; slice them per agent with ``system.state_slices`` and friends.
    """

    system: System
    t: Array
    x: Array
    u: Array
    weights: Array
    y: Array
    certificates: list[list[LMICertificate | None]]
    solve_time: Array
    #: With a ``clock``: wall seconds of each agent's step (DKF, LMI, QP), ``(T, N)``; C-MPC's whole step
    #: in every column. Without one: None.
    step_time: Array | None = None
    #: Whether the run kept its promises (:func:`~rdlmpc.agents.verdict.judge`): from :func:`simulate`'s own
    #: counts (:func:`count_run`), or, for a recording, from its replay; None when not judged.
    verdict: Verdict | None = None
    #: the decisions on the run's changes of the topology (plug and play, :mod:`~rdlmpc.agents.replug`)
    changes: tuple[Decision, ...] = ()
    #: which agents were present at each tick, ``(T, N)``; None: every agent throughout
    present: Array | None = None

    def stage_costs(self) -> Array:
        """Per tick and agent ``x_i(k)' M_i x_i(k) + u_i(k)' R_i u_i(k)``, ``(T, N)`` (eq. 14 without l1)."""
        return self.system.stage_costs(self.x[:-1], self.u)

    def cost(self) -> float:
        """The run's cost ``J = sum_k sum_i (x_i' M_i x_i + u_i' R_i u_i)`` on the true state."""
        return float(self.stage_costs().sum())


#: Compiled problems shared by every :func:`simulate` of this process that is given none: compiling
#: is the bulk of a short run's CPU, and a compiled problem depends only on its structure (its key).
SHARED_PROBLEMS = ProblemCache()


def simulate(
    scenario: Scenario,
    method: str,
    params: MethodParams = MethodParams(),
    *,
    clock: Callable[[], float] | None = None,
    problems: ProblemCache | None = None,
    decide_every: int = 1,
) -> Trajectory:
    """Run ``method`` on ``scenario`` in one process; deterministic for a given seed.

    ``decide_every`` (``run.decide_every``, a distributed method): agent ``i`` decides only on the ticks
    :func:`~rdlmpc.plant.policy.decides_at` says; on the others it only filters
    (:meth:`~rdlmpc.agents.agent.LinkAgent.coast`) and its link gets the row of its last plan, as the
    plant node applies it (``scheduled``); its certificate there is None and its solve time 0.

    ``clock`` (e.g. ``time.perf_counter``) times each agent's step into ``Trajectory.step_time``;
    the computation is the same with or without it. ``problems`` is where compiled problems are
    found or put (a :class:`~rdlmpc.protocol.problemcache.DiskProblemCache` shares them with the
    runtime's nodes); by default :data:`SHARED_PROBLEMS`. The result does not depend on it.
    """
    method = check_method(method)
    system = scenario.system
    dsys = discretise(system, scenario.Ts)
    plant = SystemPlant(system, scenario.Ts, scenario.uncertainty, scenario.noise, scenario.n_ticks, scenario.seed)
    N, T = system.n_agents, scenario.n_ticks
    u_hist, y_hist = np.zeros((T, system.n_inputs)), np.zeros((T, system.n_outputs))
    certs: list[list[LMICertificate | None]] = []
    times, steps = np.zeros((T, N)), (np.zeros((T, N)) if clock is not None else None)
    tick = clock or (lambda: 0.0)
    pnp = Replugging(method, system, scenario, params, SHARED_PROBLEMS if problems is None else problems)  # shared
    if method.centralized:
        if decide_every != 1:
            raise ValueError(f"decide_every = {decide_every}: scheduled decisions are for the distributed methods")
        central = central_agent(dsys, scenario.noise, params)
        central.warm_up()  # exactly as the node does before it is ready
        for k in range(T):
            y = plant.measure()
            t0 = tick()
            d = central.decide(k, y)
            if steps is not None:
                steps[k, :] = tick() - t0
            u = plant.apply(d.u)
            u_hist[k], y_hist[k] = u, y
            certs.append([d.certificate])
            times[k, :] = d.certificate.solve_time if d.certificate else 0.0
    else:
        agents = [link_agent(method, pnp.discrete(dsys, i), i, scenario.noise, params, pnp.cache) for i in range(N)]
        for a in agents:
            a.warm_up()  # exactly as the node does before it is ready
        ys, p = system.output_slices, iterations_of(method, params)
        for k in range(T):
            agents = pnp.before_tick(k, plant, agents)
            y = plant.measure()
            inputs, decisions = _distributed_tick(
                pnp.live(agents),
                k,
                [y[sl] for sl in ys],
                p,
                tick,
                steps[k] if steps is not None else None,
                decide_every,
            )
            u = plant.apply(pnp.inputs(inputs))
            u_hist[k], y_hist[k] = u, y
            certs.append([d.certificate if d else None for d in decisions])
            times[k] = [d.certificate.solve_time if d and d.certificate else 0.0 for d in decisions]
    x, mask = plant.history(), pnp.presence()
    return Trajectory(
        system=system,
        t=np.arange(T + 1) * scenario.Ts,
        x=x,
        u=u_hist,
        weights=plant.disturbances.weights[:T],
        y=y_hist,
        certificates=certs,
        solve_time=times,
        step_time=steps,
        verdict=judge(count_run(system, x, u_hist, certs, method, params.rd_lmpc, decide_every, mask)),
        changes=tuple(pnp.decisions),
        present=mask,
    )


def count_run(
    system: System,
    x: Array,
    u: Array,
    certs: list[list[LMICertificate | None]],
    method,
    rd_lmpc: RDLMPCParams,
    decide_every: int = 1,
    present: Array | None = None,
) -> RunCounts:
    """The reference loop's :class:`~rdlmpc.agents.verdict.RunCounts`, by the rules the replay of a recording
    applies (docs/reliability.md, "Control failures"): every link-tick's applied input counted (of an agent
    present at the tick, ``present`` ``(T, N)``; None: every one), certified when
    the link decided at the tick (not ``scheduled``) and its certificate certifies it
    (:func:`~rdlmpc.agents.verdict.input_counted`; (*) by the agent's own margin, which the replay recomputes);
    the true ``x_i(k)`` against each certificate with gains (RD-LMPC); the whole state's norm."""
    method = check_method(method)
    T, N = len(u), system.n_agents
    c = RunCounts(
        certifies=certifies_inputs(method, rd_lmpc), confidence=rd_lmpc.confidence if method.link_certificates else 0.0
    )
    for k in range(T):
        for i in range(N):
            if present is not None and not present[k, i]:
                continue  # absent (plug and play): no input, nothing to certify
            c.applied += 1
            if not method.centralized and not decides_at(k, i, decide_every):
                c.not_certified("scheduled")
                continue
            if not method.certified:
                continue
            cert = certs[k][0 if method.centralized else i]
            why = input_counted(
                cert.status if cert else None,
                cert.applied if cert else "",
                bool(cert and cert.margin >= 0.0),
                method.centralized,
            )
            if why:
                c.not_certified(why)
            else:
                c.certified += 1
            if method.link_certificates and cert is not None and cert.status != "none":
                inside = inside_set(cert.Q, x[k, system.state_slices[i]], INSIDE_TOL)
                if inside is not None:
                    c.inside_total += 1
                    c.inside += inside[0]
    norms = np.linalg.norm(x, axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        c.finite = bool(
            np.all(np.isfinite(x)) and np.all(np.isfinite(u)) and np.all(np.isfinite(system.stage_costs(x[:-1], u)))
        )
    c.x0_norm = float(norms[0]) if len(norms) else 0.0
    c.peak_norm = float(norms.max()) if len(norms) else 0.0
    return c


def _distributed_tick(
    agents: list,
    k: int,
    ys: list[np.ndarray],
    p: int,
    tick: Callable[[], float],
    steps: np.ndarray | None,
    every: int = 1,
) -> tuple[list, list]:
    """One tick of the agents, in the nodes' order: every measure, every decide (or propose, then
    ``p - 1`` cooperative iterations from the neighbours' previous iterate, then commit); with
    ``every > 1`` an agent off its schedule coasts instead (config validation keeps ``p = 1`` then).
    An agent's step time (into ``steps``, its row of the tick) is its measure half plus its decide half.
    Returns each agent's input for the plant and its decision (None off its schedule)."""
    out, measure_time = [], []
    for i, a in enumerate(agents):
        t0 = tick()
        out.append(a.measure(k, ys[i]) if a is not None else None)
        measure_time.append(tick() - t0)
    decisions, inputs = [], []
    for i, a in enumerate(agents):
        t0 = tick()
        if a is None:  # absent (plug and play): no input, no decision
            inputs.append(None)
            decisions.append(None)
            continue
        heard = {j: out[j] for j in a.neighbours}
        if not decides_at(k, i, every):
            inputs.append(a.coast(heard))
            decisions.append(None)
        else:
            decisions.append(a.decide(heard) if p == 1 else a.propose(heard))
            inputs.append(decisions[-1].u)
        if steps is not None:
            steps[i] = measure_time[i] + tick() - t0
    for q in range(1, p):
        sent = [a.outgoing_iterate(q - 1) if a is not None else None for a in agents]
        for i, a in enumerate(agents):
            if a is None:
                continue
            t0 = tick()
            a.iterate(q, {j: sent[j] for j in a.neighbours})
            if steps is not None:
                steps[i] += tick() - t0
    if p > 1:
        for i, a in enumerate(agents):
            if a is None:
                continue
            t0 = tick()
            decisions[i] = a.commit()
            inputs[i] = decisions[i].u
            if steps is not None:
                steps[i] += tick() - t0
    return inputs, decisions


__all__ = ["Trajectory", "count_run", "simulate"]
