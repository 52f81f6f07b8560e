"""One agent's whole tick, as pure code: the same object runs in the reference loop and in a node.

A tick ``k`` of agent ``i`` has two halves, split where the network is:

1. :meth:`LinkAgent.measure` with ``y_i(k)``: returns the :class:`Outgoing` estimate its
   neighbours need (``x_i(k|k-1)``, innovation, ``Sigma_i(k|k-1)``, ``lambda_max(Q_i)``, its
   last plan and ``Pi_i(k|k-1)``, the model-error shape).
2. :meth:`LinkAgent.decide` with every neighbour's :class:`Outgoing` for tick ``k`` (``None``
   for one that is missing: the agent then uses its own prediction of that neighbour):
   filtered estimates, the controller, then the DKF prediction to ``k+1`` (eq. 28).

Because the node calls exactly these two methods with exactly the decoded message contents,
a multi-process run reproduces the reference loop bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..plant.discrete import DiscreteSystem
from ..plant.system import System
from ..plant.uncertainty import NoiseSpec, noise_of
from ..plant.validate import Array
from .base import (
    ControlDecision,
    LinkController,
    LocalObservation,
    all_finite,
    control_decision,
    law_plan,
    local_observation,
    predict_neighbours,
)
from .dkf import DistributedKalmanFilter, KalmanPredictor, NeighbourEstimate
from .modelerror import DEFAULT_CONFIDENCE, WholeSpread


@dataclass(frozen=True)
class Outgoing:
    """What agent ``i`` publishes to its neighbours at tick ``k`` (the ``Estimate`` message)."""

    k: int
    x_prior: Array
    innovation: Array
    sigma: Array
    q_lmax: float
    plan: Array
    #: ``Pi_i(k|k-1)``, the model-error ellipsoid's shape (:mod:`~rdlmpc.agents.modelerror`); zeros: none
    pi: Array


@dataclass(frozen=True)
class PlanIterate:
    """What agent ``i`` sends its neighbours after iterate ``q`` of tick ``k`` (``rd_lmpc.iterations``).

    ``plan`` ``(H, n_x)``: its predicted states ``x_i(k+1 .. k+H | k)`` of that iterate; ``P`` ``(n_x, n_x)``:
    its terminal weight ``gamma Q^-1`` of the tick's certificate (the neighbourhood cost's last term).
    """

    k: int
    q: int
    plan: Array
    P: Array


#: Variance given to the configured initial state of a neighbour never heard from after tick 0.
UNHEARD_SIGMA = 1.0


def initial_prior(system: System, i: int, sigma0: float) -> tuple[Array, Array]:
    """``x_i(0|-1)`` and ``Sigma_i(0|-1)``: the known initial state, with variance ``sigma0``.

    The paper starts from a known ``x_i(0)``; ``sigma0`` says how much the filter trusts it.
    """
    a = system.agents[i]
    return np.array(a.x0, dtype=float), sigma0 * np.eye(a.n_x)


def start_estimate(system: System, j: int, k: int, sigma: float) -> Outgoing:
    """Agent ``j``'s estimate as it starts a run (its configured initial state with variance ``sigma``, no
    innovation, no plan), stamped tick ``k``: what a neighbour never heard from is taken to be."""
    x0, S0 = initial_prior(system, j, sigma)
    nb = system.agents[j]
    return Outgoing(
        k=k,
        x_prior=x0,
        innovation=np.zeros(nb.n_y),
        sigma=S0,
        q_lmax=float("nan"),
        plan=np.zeros((0, nb.n_x)),
        pi=np.zeros_like(S0),
    )


def _kept(a: Array) -> Array:
    """The filter's array ``a`` for an estimate that leaves: itself when read-only (the filter replaces its arrays,
    never writes into them, and nobody else can), else a copy."""
    return a.copy() if a.flags.writeable else a


def _estimates(used: list[Outgoing]) -> tuple[NeighbourEstimate, ...]:
    """What the DKF takes of each neighbour's estimate."""
    return tuple(NeighbourEstimate(o.x_prior, o.innovation, o.sigma, o.pi) for o in used)


class LinkAgent:
    """Agent ``i``: a distributed Kalman filter and a link controller."""

    def __init__(
        self,
        discrete: DiscreteSystem,
        i: int,
        noise: NoiseSpec,
        controller: LinkController,
        *,
        dkf_form: str = "consistent",
        sigma0: float = 1e-4,
        confidence: float = DEFAULT_CONFIDENCE,
    ) -> None:
        """``confidence``: of the model-error bound's radii and gain design (the certificate's own,
        ``rd_lmpc.confidence``, when it has one; :class:`~rdlmpc.agents.dkf.DistributedKalmanFilter`)."""
        self.i = i
        self.sigma0 = sigma0
        self.discrete = discrete
        system = self.system = discrete.system
        self.controller = controller
        model = discrete.nominal[i]
        self.neighbours = model.neighbours
        self._neighbour_dims = tuple(system.agents[j].n_x for j in self.neighbours)
        x0, S0 = initial_prior(system, i, sigma0)
        Q_w, R_v = noise_of(system.agents[i], noise)
        others = [system.agents[j] for j in self.neighbours]
        self.dkf = DistributedKalmanFilter(
            model,
            Q_w,
            R_v,
            tuple(noise_of(a, noise)[1] for a in others),
            x0,
            S0,
            form=dkf_form,
            C_neighbours=tuple(a.C for a in others),
            vertices=discrete.vertices[i],
            confidence=confidence,
        )
        self._y: Array | None = None
        self._k = -1
        self._q_lmax = float("nan")
        self._q_key = b""
        self._plan = np.zeros((0, system.agents[i].n_x))
        # What this agent last heard from each neighbour, for its own prediction when one is missing.
        self._last: dict[int, Outgoing] = {}
        self.last_decision: ControlDecision | None = None
        self._decided_at = -1  # the tick of last_decision
        # the tick between propose() and commit(): its observation, neighbour estimates and current iterate
        self._obs: LocalObservation | None = None
        self._nbs: tuple[NeighbourEstimate, ...] = ()
        self._decision: ControlDecision | None = None
        #: iterates of this tick that replaced the previous one (cooperative iterations)
        self.iterations_moved = 0
        #: roll the certified law out as the input plan when the controller has none (the node turns
        #: it off with ``run.input_plans = false``: nobody would read it)
        self.plan_inputs = True

    def carry_from(self, old: "LinkAgent") -> None:
        """Continue ``old``'s run in this agent, built for a new topology (plug and play,
        :mod:`~rdlmpc.agents.replug`): its own filter's prior, covariance and model-error shape, which are
        about ``x_i`` alone and stay valid across the change (docs/modelling.md, "Across a change of the
        topology"), its last plan and ``lambda_max(Q)`` (what its neighbours are told), and what it last
        heard from the neighbours it keeps. The controller starts afresh: its gains were for the old model."""
        self.dkf.own.x_prior = old.dkf.own.x_prior.copy()
        self.dkf.own.sigma = old.dkf.own.sigma.copy()
        self.dkf.own.pi, self.dkf.pi = old.dkf.own.pi.copy(), old.dkf.pi.copy()
        self._k, self._plan, self._q_lmax, self._q_key = old._k, old._plan, old._q_lmax, old._q_key
        self._last = {j: o for j, o in old._last.items() if j in self.neighbours}
        self.plan_inputs = old.plan_inputs

    @property
    def last_observation(self) -> LocalObservation | None:
        """What the controller saw at this agent's last tick (None before its first): the data a plug-and-play
        redesign starts from (:mod:`~rdlmpc.agents.replug`)."""
        return self._obs

    def measure(self, k: int, y: Array) -> Outgoing:
        """First half of tick ``k``: take ``y_i(k)``, return the estimate to publish."""
        self._k, self._y = k, np.asarray(y, dtype=float)
        dkf = self.dkf
        return Outgoing(
            k=k,
            x_prior=_kept(dkf.x_prior),
            innovation=dkf.innovation(self._y),
            sigma=_kept(dkf.sigma),
            q_lmax=self._q_lmax,
            plan=self._plan,
            pi=_kept(dkf.pi),
        )

    def substitute(self, j: int, k: int) -> Outgoing:
        """Own prediction of neighbour ``j`` at tick ``k`` when its estimate is missing.

        Its last plan's entry for ``k`` (or its last prior), a zero innovation (no news), and its
        last covariance inflated by the plan's age, so the filter trusts it less.
        """
        last = self._last.get(j)
        nb = self.system.agents[j]
        if last is None:  # never heard from it: start from the configured initial state
            # At tick 0 that prior is what the neighbour itself starts from (common knowledge, bar its
            # innovation); later, or for an agent that rejoins a run, x0 is stale: trusted far less.
            return start_estimate(self.system, j, k, self.sigma0 if k == 0 else UNHEARD_SIGMA)
        age = k - last.k
        # plan[n] is x_j(last.k + n | last.k - 1)
        x = last.plan[age] if 0 < age < last.plan.shape[0] else last.x_prior
        return Outgoing(
            k=k,
            x_prior=np.array(x),
            innovation=np.zeros(nb.n_y),
            sigma=last.sigma * (1.0 + age),
            q_lmax=last.q_lmax,
            pi=last.pi * (1.0 + age),
            plan=last.plan[age:] if age < last.plan.shape[0] else np.zeros((0, nb.n_x)),
        )

    def hear_late(self, j: int, out: Outgoing) -> None:
        """Neighbour ``j``'s estimate ``out`` came after its tick was decided: it is kept for :meth:`substitute`
        (the newest heard wins), so a neighbour whose estimates keep missing their tick is predicted from its
        newest one, with a covariance inflated by its age, not from the start as one never heard from."""
        last = self._last.get(j)
        if j in self.neighbours and out.k < self._k + 1 and (last is None or out.k > last.k):
            self._last[j] = out

    def warm_up(self) -> None:
        """Solve once at the initial state and forget it, so the first real tick is not the slow one.

        cvxpy compiles a problem on its first solve (~0.1-1 s); a node does this before it says it
        is ready. The controller's state is restored, and Clarabel starts every solve cold, so the
        run is bit-identical to one without a warm-up (the runtime tests check it).
        """
        warm = getattr(self.controller, "warm_up", None)
        if warm is None:
            return
        warm(self.initial_observation())

    def initial_observation(self) -> LocalObservation:
        """What the controller sees before tick 0 (:meth:`warm_up`'s data, and the check before a run's,
        :mod:`~rdlmpc.agents.feasibility`): the initial estimate, the neighbours' configured initial states
        with the covariances tick 0 will have, no plans."""
        z = np.concatenate([initial_prior(self.system, j, 1.0)[0] for j in self.neighbours] or [np.zeros(0)])
        # the error covariances tick 0 will have: each neighbour starts from the same configured sigma0
        nbs = []
        for j in self.neighbours:
            x0, S0 = initial_prior(self.system, j, self.sigma0)
            nbs.append(NeighbourEstimate(x0, np.zeros(self.system.agents[j].n_y), S0))
        return LocalObservation(
            k=0,
            x_hat=self.dkf.x_prior.copy(),
            z_hat=z,
            neighbour_plans=tuple(np.zeros((0, self.system.agents[j].n_x)) for j in self.neighbours),
            neighbour_q_lmax=tuple(float("nan") for _ in self.neighbours),
            x_cov=self.dkf.filtered_cov(),
            z_cov=tuple(self.dkf.neighbour_filtered_cov(b, nb) for b, nb in enumerate(nbs)),
            x_set=self.dkf.pi,
            z_set=tuple(np.zeros_like(nb.sigma) for nb in nbs),
        )

    def decide(self, neighbours: dict[int, Outgoing | None]) -> ControlDecision:
        """Second half of tick ``k``: controller, then the DKF prediction to ``k+1``.

        :meth:`propose` then :meth:`commit`; with cooperative iterations the node and the reference loop
        call :meth:`iterate` in between.
        """
        self.propose(neighbours)
        return self.commit()

    def propose(self, neighbours: dict[int, Outgoing | None], solve_budget: float | None = None) -> ControlDecision:
        """The controller's first plan of tick ``k`` (iterate 0), not applied yet (:meth:`commit`); ``solve_budget``:
        :attr:`~rdlmpc.agents.base.LocalObservation.solve_budget` (real time; None: no limit)."""
        if self._y is None:
            raise RuntimeError("LinkAgent.propose: measure() must come first in a tick")
        k = self._k
        used = self._heard(neighbours)
        nbs = _estimates(used)
        x_hat, x_cov, x_set = self.dkf.filtered_sets(self._y)
        z = [self.dkf.neighbour_filtered_sets(b, nb) for b, nb in enumerate(nbs)]
        z_hat = np.concatenate([zb for zb, _, _ in z] or [np.zeros(0)])
        obs = local_observation(
            k=k,
            x_hat=x_hat,
            z_hat=z_hat,
            neighbour_plans=tuple(o.plan for o in used),
            neighbour_q_lmax=tuple(o.q_lmax for o in used),
            x_cov=x_cov,
            z_cov=tuple(cov for _, cov, _ in z),
            x_set=x_set,
            z_set=tuple(p for _, _, p in z),
            solve_budget=solve_budget,
        )
        self._obs, self._nbs = obs, nbs
        self._decision = self.controller.step(obs)
        self.iterations_moved = 0
        return self._decision

    def _heard(self, neighbours: dict[int, Outgoing | None]) -> list[Outgoing]:
        """Each neighbour's estimate of this tick, or this agent's own prediction of it (:meth:`substitute`)."""
        used: list[Outgoing] = []
        for j in self.neighbours:
            nb = neighbours.get(j)
            if nb is None:
                nb = self.substitute(j, self._k)
            else:
                self._last[j] = nb
            used.append(nb)
        return used

    def applied_guess(self, k: int) -> Array:
        """The input the plant applies to this link at tick ``k`` when this agent sent nothing for it
        (plant/policy.py): the row of its last input plan for ``k``; once the plan is spent the plant holds
        what it applied last, the plan's last row (the input itself without a plan); zero before any."""
        d = self.last_decision
        if d is None:
            return np.zeros(self.system.agents[self.i].n_u)
        row = k - self._decided_at - 1
        plan = np.asarray(d.u_plan, dtype=float)
        if plan.ndim != 2 or plan.shape[0] == 0 or row < 0:
            return np.asarray(d.u, dtype=float)
        return plan[min(row, plan.shape[0] - 1)].copy()

    def coast(self, neighbours: dict[int, Outgoing | None]) -> Array:
        """Tick ``k`` without the controller (second half, instead of :meth:`decide`): for an agent that fell
        behind in real time, whose input for ``k`` would reach the plant too late to matter.

        The filter takes ``y_i(k)`` as always and predicts with :meth:`applied_guess`, what the plant
        applies from this agent's last plan; the own state plan shifts by one tick. Costs the DKF only.
        Returns the input assumed applied.
        """
        if self._y is None:
            raise RuntimeError("LinkAgent.coast: measure() must come first in a tick")
        nbs = _estimates(self._heard(neighbours))
        u = self.applied_guess(self._k)
        self.dkf.update(self._y, u, nbs)
        self._plan = self._plan[1:]
        self._y = None
        return u

    def outgoing_iterate(self, q: int) -> PlanIterate:
        """The plan of the current iterate ``q`` for the neighbours, with the terminal weight."""
        d = self._decision
        c = d.certificate
        P = c.P if c is not None and all_finite(c.Q) else np.full((self.dkf.x_prior.shape[0],) * 2, np.nan)
        return PlanIterate(k=self._k, q=q, plan=np.asarray(d.plan, dtype=float), P=P)

    def iterate(self, q: int, neighbours: dict[int, PlanIterate | None]) -> ControlDecision:
        """Iterate ``q >= 1`` of tick ``k`` from the neighbours' iterate ``q - 1`` (None: missed, its
        previous plan kept). A controller without iterations keeps its decision."""
        it = getattr(self.controller, "iterate", None)
        if it is None or self._decision is None:
            return self._decision
        obs = self._obs
        plans, Ps, shifted = [], [], []
        at = 0
        for b, j in enumerate(self.neighbours):
            d = self._neighbour_dims[b]
            got = neighbours.get(j)
            ok = got is not None and got.plan.ndim == 2 and got.plan.shape[1] == d and got.plan.shape[0] >= 1
            if ok:
                # x_j(k + n | k) at index n, as predict_neighbours reads a plan; index 0 is never read
                shifted.append(np.vstack([obs.z_hat[at : at + d], got.plan[:-1]]))
                plans.append(got.plan)
                Ps.append(got.P if all_finite(np.asarray(got.P)) else None)
            else:
                shifted.append(obs.neighbour_plans[b])
                plans.append(None)
                Ps.append(None)
            at += d
        self._decision, moved = it(replace(obs, neighbour_plans=tuple(shifted)), tuple(plans), tuple(Ps))
        self.iterations_moved += int(moved)
        return self._decision

    def commit(self, late: bool = False) -> ControlDecision:
        """Apply the current iterate: input plan, the DKF prediction to ``k+1``, the plan for the next tick.

        ``late`` (real time): the input comes too late for tick ``k``, so the plant applies there what this
        agent's previous plan says (:meth:`applied_guess`), and the filter predicts with that, not with the
        input decided now; the plant applies this decision's plan from the next tick on.
        """
        if self._decision is None:
            raise RuntimeError("LinkAgent.commit: propose() must come first in a tick")
        decision, obs, nbs = self._decision, self._obs, self._nbs
        applied = self.applied_guess(self._k) if late else decision.u
        if self.plan_inputs and decision.u_plan.size == 0 and decision.certificate is not None and len(decision.plan):
            # no inputs planned by the controller itself: its certified law on its own prediction
            ahead = getattr(self.controller, "z_ahead", None)  # the step's rows, when the controller kept them
            H, dims = len(decision.plan), self._neighbour_dims
            z_plan = predict_neighbours(obs, H + 1, dims)[1:] if ahead is None else ahead(obs, H, dims)
            u_plan = law_plan(decision.certificate, decision.plan, z_plan, self.system.agents[self.i].u_max)
            decision = control_decision(
                u=decision.u,
                certificate=decision.certificate,
                plan=decision.plan,
                qp_status=decision.qp_status,
                u_plan=u_plan,
            )
        self.dkf.update(self._y, applied, nbs)
        cert = decision.certificate
        if cert is not None and all_finite(cert.Q):
            key = cert.Q.tobytes()  # the same Q for many steps with lmi_reuse: one eigvalsh per Q
            if key != self._q_key:
                self._q_key, self._q_lmax = key, float(np.linalg.eigvalsh(cert.Q).max())
        self._plan = decision.plan
        self._y = None
        self._decision = None
        self.last_decision, self._decided_at = decision, self._k
        return decision


def whole_spread(discrete: DiscreteSystem) -> WholeSpread:
    """The whole system's vertex differences per agent and vertex (:class:`~rdlmpc.agents.modelerror.WholeSpread`):
    ``Phi, Gam`` with agent ``i`` at vertex ``l`` and every other agent at its centre, less the nominal's."""
    system = discrete.system
    Phi0, Gam0 = discrete.whole_nominal()
    centre = np.concatenate([np.full(a.n_vertices, 1.0 / a.n_vertices) for a in system.agents])
    dPhi, dGam = [], []
    for i, a in enumerate(system.agents):
        Ps, Gs = [], []
        for l in range(a.n_vertices):
            w = centre.copy()
            w[system.weight_slices[i]] = np.eye(a.n_vertices)[l]
            P, G = discrete.whole_at(w)
            Ps.append(P - Phi0)
            Gs.append(G - Gam0)
        dPhi.append(np.array(Ps))
        dGam.append(np.array(Gs))
    return WholeSpread(dPhi, dGam)


class CentralAgent:
    """C-MPC's single controller with a centralized Kalman predictor on every measurement (with the
    whole system's model-error bound, :func:`whole_spread`)."""

    def __init__(self, discrete: DiscreteSystem, noise: NoiseSpec, controller, *, sigma0: float = 1e-4) -> None:
        from scipy.linalg import block_diag  # here: the agents of a distributed method never need scipy.linalg

        system = discrete.system
        Phi, Gam = discrete.whole_nominal()
        covs = [noise_of(a, noise) for a in system.agents]
        self.kf = KalmanPredictor(
            Phi,
            Gam,
            system.output_matrix(),
            block_diag(*[c[0] for c in covs]),
            block_diag(*[c[1] for c in covs]),
            system.x0_vector(),
            sigma0 * np.eye(system.n_states),
            model_error=whole_spread(discrete),
        )
        self.controller = controller

    def warm_up(self) -> None:
        """See :meth:`LinkAgent.warm_up`."""
        self.controller.warm_up(self.kf.x_prior.copy())

    def decide(self, k: int, y: Array) -> ControlDecision:
        """All inputs for tick ``k`` from all measurements ``y(k)``."""
        y = np.asarray(y, dtype=float)
        decision = self.controller.step(k, self.kf.filtered(y))
        self.kf.update(y, decision.u)
        return decision
