"""Eq. 20 (and C-MPC's KBM LMI) at the initial estimate, before a run, with a hint when it has no solution.

Pure: the controllers are built exactly as the nodes build them (:mod:`~rdlmpc.agents.build`, the same
parameters and compiled problems) and stepped once at the data a node's warm-up solves at
(:meth:`~rdlmpc.agents.agent.LinkAgent.initial_observation`: the initial estimate, ``beta`` from the
neighbours' initial states, the error ellipsoids of tick 0). A solve counts when its blocks pass the
eigenvalue check at the returned values (the controller's own acceptance, ``LMICertificate.ok``), never by
the solver's status.

When an agent has no certified solution, the same solve is tried again on that agent only, with one
datum changed at a time by :data:`HINT_FACTOR` (:data:`TRIALS`): its input bound raised, its initial
state nearer the origin, its neighbours' initial states nearer the origin (a smaller interaction bound
``beta``), the couplings into it weaker, and the ``alpha beta`` grid :data:`ALPHA_GRID`. What makes it
feasible is the hint: the cause is that datum.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..plant.discrete import DiscreteSystem, discretise
from ..plant.system import Coupling, System
from ..plant.uncertainty import NoiseSpec
from .base import LMICertificate
from .build import central_agent, link_agent
from .compiled import ProblemCache
from .methods import Method, MethodParams

__all__ = [
    "ALPHA_GRID",
    "HINT_FACTOR",
    "TRIALS",
    "Infeasible",
    "certificate_at_start",
    "check_cmpc",
    "check_rdlmpc",
    "feasible_at_start",
]

#: How much each trial changes its datum: one decade, enough to show a cause, small enough to stay a hint.
HINT_FACTOR = 10.0
#: ``alpha beta`` values of the trial on the contraction eq. 20 demands (``rd_lmpc.alpha_search``), from
#: little to much: eq. 20's feasibility depends on it, and one fixed value may miss every feasible one.
ALPHA_GRID = (0.01, 0.05, 0.15, 0.3, 0.5, 0.7, 0.9)
#: The solver status of a numerical failure (a Clarabel panic or error), not a proof of infeasibility.
SOLVER_FAILED = "solver_error"
#: The trials of the hint, in order: (name, what the message says made it feasible).
TRIALS = (
    ("u_max", f"u_max x{HINT_FACTOR:g} (the input bound is the cause: raise u_max)"),
    ("x0", f"x0 /{HINT_FACTOR:g} (the initial state is outside every certified set: start nearer the origin)"),
    (
        "beta",
        f"the neighbours' x0 /{HINT_FACTOR:g} (the interaction bound beta is the cause: start the "
        "neighbours nearer the origin)",
    ),
    ("coupling", f"the couplings into it /{HINT_FACTOR:g} (the coupling is the cause: weaken it, or shorten Ts)"),
    ("alpha", f"rd_lmpc.alpha_search = {list(ALPHA_GRID)} (the contraction alpha beta is the cause)"),
)


@dataclass(frozen=True)
class Infeasible:
    """An agent (or C-MPC's whole system) whose LMI has no certified solution at the initial estimate."""

    who: str  #: ``agent 'r0'`` or ``the whole system (c-mpc)``
    detail: str  #: what the solve said: solver status, smallest eigenvalue
    feasible_with: tuple[str, ...]  #: the :data:`TRIALS` (their sentences) that made it feasible
    tried: tuple[str, ...]  #: the trials' names
    lmi: str = "eq. 20"  #: which LMI: ``eq. 20`` (RD-LMPC's) or ``KBM's LMI`` (C-MPC's)

    def message(self) -> str:
        """One line: who, what fails, what to change."""
        head = f"{self.who}: {self.lmi} has no certified solution at x0 ({self.detail})"
        if self.feasible_with:
            return f"{head}; feasible with {' and with '.join(self.feasible_with)}"
        why = (
            "the solver failed numerically, so no certificate was found but none is proven not to exist; "
            if self.detail.startswith(f"solver {SOLVER_FAILED}")
            else ""
        )
        return (
            f"{head}; still infeasible with each of {', '.join(self.tried)} changed by x{HINT_FACTOR:g}: "
            f"{why}its vertices may share no quadratic Lyapunov function under this input; narrow the vertices' "
            "spread or change run.Ts"
        )


def certificate_at_start(
    method: str,
    discrete: DiscreteSystem,
    i: int,
    noise: NoiseSpec,
    params: MethodParams,
    cache: ProblemCache | None = None,
) -> LMICertificate | None:
    """Agent ``i``'s certificate of one step at the warm-up's data (module docstring)."""
    agent = link_agent(method, discrete, i, noise, params, cache)
    return agent.controller.step(agent.initial_observation()).certificate


def feasible_at_start(cert: LMICertificate | None) -> bool:
    """The step found a certified solution at these data (the eigenvalue check passed: not a fallback)."""
    return cert is not None and not cert.fallback and bool(np.isfinite(cert.gamma))


def _detail(cert: LMICertificate | None) -> str:
    if cert is None:
        return "no certificate"
    status = cert.solver_status.rstrip(": ") or "no status"
    eig = [e for e in cert.lmi_min_eig if np.isfinite(e)]
    return f"solver {status}, smallest eigenvalue {min(eig):.3g}" if eig else f"solver {status}"


def _scaled_agent(system: System, i: int, **changes) -> System:
    agents = list(system.agents)
    agents[i] = replace(agents[i], **changes)
    return replace(system, agents=tuple(agents))


def _trial(name: str, system: System, i: int, params: MethodParams) -> tuple[System, MethodParams]:
    """The system and parameters of trial ``name`` on agent ``i``."""
    a = system.agents[i]
    f = HINT_FACTOR
    if name == "u_max":
        return _scaled_agent(system, i, u_max=a.u_max * f), params
    if name == "x0":
        return _scaled_agent(system, i, x0=a.x0 / f), params
    if name == "beta":
        for j in system.neighbours(i):
            system = _scaled_agent(system, j, x0=system.agents[j].x0 / f)
        return system, params
    if name == "coupling":
        into = tuple(
            Coupling(src=c.src, dst=c.dst, A=tuple(m / f for m in c.A)) if c.dst == a.name else c
            for c in system.couplings
        )
        return replace(system, couplings=into), params
    if name == "alpha":
        return system, replace(params, rd_lmpc=replace(params.rd_lmpc, alpha_search=ALPHA_GRID))
    raise ValueError(name)


def _hint(
    method: str, discrete: DiscreteSystem, i: int, noise: NoiseSpec, params: MethodParams, cache: ProblemCache | None
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(sentences of the trials that made agent i feasible, names of the trials run)``."""
    system = discrete.system
    ok, tried = [], []
    for name, sentence in TRIALS:
        if name in ("beta", "coupling") and not system.neighbours(i):
            continue  # no neighbours: no interaction to blame
        if name == "alpha" and tuple(params.rd_lmpc.alpha_search) == ALPHA_GRID:
            continue
        tried.append(name)
        s, p = _trial(name, system, i, params)
        d = discrete if s is system else discretise(s, discrete.Ts)
        if feasible_at_start(certificate_at_start(method, d, i, noise, p, cache)):
            ok.append(sentence)
    return tuple(ok), tuple(tried)


def check_rdlmpc(
    discrete: DiscreteSystem, noise: NoiseSpec, params: MethodParams, cache: ProblemCache | None = None
) -> list[Infeasible]:
    """Every RD-LMPC agent whose eq. 20 has no certified solution at its initial estimate, with its hint."""
    out = []
    for i, a in enumerate(discrete.system.agents):
        cert = certificate_at_start(Method.RD_LMPC, discrete, i, noise, params, cache)
        if not feasible_at_start(cert):
            ok, tried = _hint(Method.RD_LMPC, discrete, i, noise, params, cache)
            out.append(Infeasible(f"agent {a.name!r}", _detail(cert), ok, tried))
    return out


def check_cmpc(discrete: DiscreteSystem, noise: NoiseSpec, params: MethodParams) -> Infeasible | None:
    """C-MPC's KBM LMI at the initial estimate of the whole system; on failure the input-bound and
    initial-state trials (the same controller re-stepped: its problem takes both as parameters)."""
    central = central_agent(discrete, noise, params)
    ctrl = central.controller
    x0 = central.kf.x_prior.copy()
    cert = ctrl.step(0, x0).certificate
    if feasible_at_start(cert):
        return None
    ok = []
    u_max = ctrl.u_max
    try:
        ctrl.u_max = u_max * HINT_FACTOR  # this check's own controller, never a run's
        if feasible_at_start(ctrl.step(0, x0).certificate):
            ok.append(TRIALS[0][1])
    finally:
        ctrl.u_max = u_max
    if feasible_at_start(ctrl.step(0, x0 / HINT_FACTOR).certificate):
        ok.append(TRIALS[1][1])
    return Infeasible("the whole system (c-mpc)", _detail(cert), tuple(ok), ("u_max", "x0"), lmi="KBM's LMI")
