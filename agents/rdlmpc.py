"""RD-LMPC: the per-agent robust LMI (eq. 20) and the Lasso QP (eq. 11-12) in one controller.

Each step, agent ``i``:

1. predicts its neighbours' states ``z(k+n)`` over the horizon from what they sent (their
   filtered estimate now, their last plan after that);
2. fixes ``beta`` (a bound on ``||z||^2``) and ``alpha`` by the documented rules below and
   solves the LMI of eq. 20 (:class:`~rdlmpc.agents.lmi.AgentLMI`) for ``gamma, Q, F, K``;
   the solution is accepted only if every block's smallest eigenvalue, computed with numpy
   at the returned values, is ``>= -cert_tol``; otherwise the last certified gains are used
   and the certificate says so. With ``lmi_reuse`` the last certified solution is first
   re-checked, by the same eigenvalues, at this step's data; if it still certifies it is kept
   (status ``reused``) and eq. 20 is not solved (see "Reuse" below);
3. with ``horizon > 0``, solves the l1-regularised QP (:class:`~rdlmpc.agents.horizon_qp.HorizonQP`)
   with terminal cost ``x' P x`` (``P = gamma Q^-1``) and terminal set ``x' Q^-1 x <= 1``, and
   applies its first input; with ``horizon = 0`` (or a failed QP) it applies the LMI law
   ``u = F x + K z`` (eq. 9). Either way the input is saturated to ``|u| <= u_max``.

The rules (math notes, section 2; ``docs/modelling.md``):

* ``beta_rule = "predicted"``: ``beta = beta_margin * max_n ||z(k+n)||^2`` over the predicted
  neighbour states, floored at ``epsilon * ||x(k|k)||^2`` (our reading of the paper's
  ``epsilon = 0.01``: the interaction bound never falls below 1 % of the agent's own size);
  ``"ellipsoid"``: ``beta = sum_j lambda_max(Q_j)`` from the neighbours' last certificates
  (the invariant-ellipsoid contract), falling back to ``"predicted"`` while one is unknown.
* **kappa and theta.** ``alpha = kappa / beta``: the product ``kappa = alpha beta`` is the scale-free
  knob (the contraction the LMI demands). A solve of eq. 20 first tries the last certified ``kappa``
  and keeps it if it certifies (one solve); otherwise (the first solve, or it fails) it solves at
  every value of the grid ``alpha_search`` and keeps the largest ``kappa`` whose certified ``gamma`` is
  within :data:`KAPPA_GAMMA_FACTOR` of the smallest (:func:`choose_kappa`). ``alpha_search = []``
  fixes ``kappa = alpha_beta``. Young's ``theta`` of the input LMI, per input row, is the ratio
  that makes the last certified solution's input bound exact at this ``beta``
  (:func:`~rdlmpc.agents.lmi.young_theta`, clipped to :data:`THETA_RANGE`; 1 at the first solve).
  Both rules: ``docs/modelling.md``, "The input bound without sqrt2".

**Reuse** (``lmi_reuse = True``; off in the paper preset). What the stability argument needs at
step ``k`` is *a* solution of eq. 20 at this step's data (``x(k|k)``, ``alpha``, ``beta``), not
the smallest ``gamma``: then ``V = x' P x`` decreases as (*) of :mod:`~rdlmpc.agents.lmi` says
for every vertex. The last certified ``(gamma, Q, Y, K)`` is such a solution whenever its blocks,
evaluated at the new data, pass the same eigenvalue check a fresh solve must pass; that check
costs three small ``eigvalsh`` calls against an SDP solve (docs/performance.md). Eq. 20 is solved afresh
when the check fails (e.g. ``beta`` grew) or, if ``lmi_max_age > 0``, the solution is that
many steps old. On the paper preset this solves a small fraction of the steps at a closed-loop
cost within seed noise (``docs/performance.md`` has the figures).

**Headroom** (``lmi_headroom = rho > 1``, with ``lmi_reuse`` only). The minimum-``gamma``
solution is tight: ``x(k|k)`` lies on its ellipsoid's boundary, so the next step's check fails
as soon as the estimate grows a little (the start-up transient) or ``beta`` does. A fresh solve
is therefore made at ``(rho x, rho^2 beta)`` and certified at the actual data
(:meth:`~rdlmpc.agents.lmi.AgentLMI.solve_with_headroom`): a solution of eq. 20 at this step,
not the smallest ``gamma``, that keeps certifying while ``x' Q^-1 x`` and ``beta`` grow by up to
``rho^2``. With ``rho = 1.1`` (the ``fast`` preset) the warm-up's solution certifies
every step of the paper preset (3 seeds, and N = 32 for 10 s): eq. 20 is solved once per
agent, before the run. Without headroom 20 solves in 1,800 steps, 23 to 29 agents of 32 at
each of ticks 0 and 1: in real time that burst was the only source of deadline misses at
N = 32 (``docs/performance.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array
from . import lapack
from .base import (
    STATUS_FALLBACK,
    STATUS_NONE,
    STATUS_OPTIMAL,
    STATUS_REUSED,
    ControlDecision,
    LMICertificate,
    LocalObservation,
    all_finite,
    any_nonzero,
    certificate,
    control_decision,
    predict_neighbours,
    saturate,
)
from .certify import InputCertifier
from .compiled import ProblemCache
from .cooperation import Neighbourhood, rollout
from .horizon_qp import HorizonQP
from .lapack import sqrtm_psd
from .lmi import AgentLMI, young_theta
from .modelerror import chi2_quantile, combined_root, radius
from .rdlmpc_params import RDLMPCParams

#: How many covariance patterns :meth:`RDLMPCController.error_bounds` keeps (the converged filter cycles
#: through 2 on the chain; a few more cost nothing).
ERROR_BOUNDS_KEPT = 4
#: Young's ``theta`` of the input LMI is clipped to this range (module docstring, "kappa and theta"): outside it the
#: factor on the smaller term exceeds sqrt(1 + 1e3), so little is left to gain, and the other factor is 1 to 5e-4.
THETA_RANGE = (1e-3, 1e3)
#: :func:`choose_kappa`: the largest grid ``kappa`` whose ``gamma`` is at most this factor above the smallest
#: (``docs/modelling.md``, "Choosing kappa": the closed loop prefers more contraction than the smallest ``gamma``).
KAPPA_GAMMA_FACTOR = 2.0
#: ``LMICertificate.applied``: which input went to the plant.
APPLIED_QP, APPLIED_LAW, APPLIED_NONE = "qp", "law", "none"


def error_bounds(
    x_cov: Array,
    z_cov: tuple[Array, ...],
    chi2_x: float,
    chi2_z: float,
    n: int,
    x_set: Array | None = None,
    z_set: tuple[Array, ...] = (),
) -> tuple[Array | None, float]:
    """:meth:`RDLMPCController.error_bounds` of these covariances, model-error shapes and quantiles (uncached).

    Without a model-error shape (none, or zeros) the sets of the noise alone: ``E = sqrt(chi2_x) Sigma^1/2``,
    ``r_z = sqrt(chi2_z max_j lambda_max(Sigma_j))``. With one, ``E E'`` is the outer ellipsoid of
    ``{e_s' Sigma^-1 e_s <= chi2_x} + Ell(Pi)`` (:func:`~rdlmpc.agents.modelerror.combined_shape`) and
    ``r_z`` adds ``sqrt(sum_j lambda_max(Pi_j))`` (:func:`~rdlmpc.agents.modelerror.radius`).
    """
    E = None
    if chi2_x > 0 and x_cov.shape == (n, n):
        if x_set is not None and x_set.shape == (n, n) and any_nonzero(x_set):
            E = combined_root(chi2_x, x_cov, x_set)
        else:
            E = np.sqrt(chi2_x) * sqrtm_psd(x_cov)
    r = 0.0
    if chi2_z > 0 and z_cov:
        if any(map(any_nonzero, z_set)):
            r = radius(chi2_z, list(z_cov), list(z_set))
        else:
            r = float(np.sqrt(chi2_z * max(float(lapack.eigvalsh(np.asarray(S, dtype=float)).max()) for S in z_cov)))
    return E, max(r, 0.0)


def choose_kappa(sols: list[LMICertificate]) -> LMICertificate | None:
    """Of solves of eq. 20 at several ``kappa``, the one with the largest ``kappa`` whose certified ``gamma`` is within
    :data:`KAPPA_GAMMA_FACTOR` of the smallest certified ``gamma`` (None: none certified). Module docstring,
    "kappa and theta"; ``docs/modelling.md``, "Choosing kappa"."""
    ok = [s for s in sols if s.ok]
    if not ok:
        return None
    g = min(s.gamma for s in ok)
    return max((s for s in ok if s.gamma <= KAPPA_GAMMA_FACTOR * g), key=lambda s: s.alpha * s.beta)


class RDLMPCController:
    """RD-LMPC for agent ``i`` (implements :class:`~rdlmpc.agents.base.LinkController`)."""

    def __init__(
        self,
        nominal: AgentModel,
        vertices: tuple[AgentModel, ...],
        u_max: Array,
        params: RDLMPCParams = RDLMPCParams(),
        cache: ProblemCache | None = None,
        *,
        M: Array | None = None,
        R: Array | None = None,
        S: Array | None = None,
        neighbourhood: Neighbourhood | None = None,
    ) -> None:
        """``M``, ``R``: the agent's weights (default ``I``); ``S``: its Lasso weight (default ``params.S I``);
        ``neighbourhood``: the coupled models of the agent and its neighbours, for :meth:`iterate`."""
        self.params = params
        self.nominal = nominal
        n, m = nominal.B.shape
        self.n, self.m, self.p = n, m, nominal.D.shape[1]
        self.neighbour_dims = nominal.neighbour_dims
        self.u_max = np.asarray(u_max, dtype=float)
        M = np.eye(n) if M is None else np.asarray(M, dtype=float)
        R = np.eye(m) if R is None else np.asarray(R, dtype=float)
        S = params.S * np.eye(m) if S is None else np.asarray(S, dtype=float)
        self.M, self.R = M, R
        self.lmi = AgentLMI(
            vertices,
            M,
            R,
            self.u_max,
            tie_break=params.tie_break,
            cert_tol=params.cert_tol,
            backend=params.backend,
            cache=cache,
            feedforward=params.feedforward,
        )
        self.certifier = InputCertifier(self.lmi._ABD, M, R)
        # eq. 20 without feed-forward (K = 0), solved only at a step where no input satisfies (*) for the whole
        # ball under this step's (F, K): its law u = F x does not depend on z, so it certifies (docs/modelling.md,
        # "Certified applied input"). Built here, so the launcher compiles it with the rest.
        self.lmi_no_ff = (
            AgentLMI(
                vertices,
                M,
                R,
                self.u_max,
                tie_break=params.tie_break,
                cert_tol=params.cert_tol,
                backend=params.backend,
                cache=cache,
                feedforward=False,
            )
            if params.feedforward and params.certify_input != "off" and self.p
            else None
        )
        # chi-square quantiles of the own (n) and the stacked neighbours' (p) estimation errors
        self.chi2_x = chi2_quantile(params.confidence, n)
        self.chi2_z = chi2_quantile(params.confidence, self.p)
        self.qp = (
            HorizonQP(
                nominal,
                M,
                R,
                S,
                self.u_max,
                params.horizon,
                terminal_set=params.terminal_set,
                backend=params.backend,
                cache=cache,
                certify=vertices if params.certify_input in ("constraint", "sdp") else (),
                cert_form="soc" if params.certify_input == "constraint" else "sdp",
            )
            if params.horizon > 0
            else None
        )
        self.last: LMICertificate | None = None
        self.age = 0  # steps since eq. 20 was last solved (lmi_reuse)
        #: error_bounds' last results by the covariances' bits (a converged filter's cycle through a few values)
        self._errs: dict[tuple, tuple[Array | None, float]] = {}
        self._gains_key: tuple | None = None
        self._gains: tuple[Array, Array] = (np.zeros((0, 0)), np.zeros((0, 0)))
        self.neighbourhood = neighbourhood
        #: this tick's data for :meth:`iterate`: (x, certified solution, multipliers, input plan, decision)
        self._tick: _TickContext | None = None
        #: ``certify_ball = "error"``: this tick's ``(z_hat, r_z^2)``, the ball (*) is certified on; None: the beta-ball
        self._ball: tuple[Array, float] | None = None
        #: the last certificate of :meth:`_solve_eq20` came from its K = 0 re-solve: that form is tried at the kept
        #: kappa before the grids (one solve instead of two grids while the feed-forward form has none)
        self._no_ff_kept = False
        #: solves of eq. 20 this step left out at its ``solve_budget`` (:meth:`_solve_eq20`; 0: none)
        self._cut = 0
        #: the last step's ``(obs, neighbour_dims, predict_neighbours(obs, H + 1, neighbour_dims))``: its first ``H``
        #: rows are the step's ``z_pred``, its last ``H`` what the agent's law plan rolls out on (:meth:`z_ahead`)
        self._ahead: tuple[LocalObservation, tuple[int, ...], Array] | None = None

    # -- rules ---------------------------------------------------------------------------
    def beta(self, obs: LocalObservation, z_pred: Array, r_z: float | None = None) -> float:
        """``beta`` by the rule; with ``confidence > 0`` the predicted norms are inflated by the
        neighbours' error radius ``r_z`` (:meth:`error_bounds`, computed if not given): ``(||z_n|| + r_z)^2``."""
        p = self.params
        floor = p.epsilon * float(obs.x_hat @ obs.x_hat)
        if p.beta_rule == "ellipsoid" and obs.neighbour_q_lmax and all(np.isfinite(obs.neighbour_q_lmax)):
            return max(float(sum(obs.neighbour_q_lmax)), floor, 1e-300)
        zn = math.sqrt(float(np.maximum.reduce(np.add.reduce(z_pred**2, axis=1)))) if z_pred.size else 0.0
        zz = (zn + (self.error_bounds(obs)[1] if r_z is None else r_z)) ** 2
        return max(p.beta_margin * zz, floor, 1e-300)

    def error_bounds(self, obs: LocalObservation) -> tuple[Array | None, float]:
        """``(E, r_z)``: ``{x_hat + E w : ||w|| <= 1}`` holds ``{x_hat + e : e' Sigma_i^-1 e <= chi2_n}`` plus the
        model-error set ``Ell(Pi_i)`` (None: no error known), and ``r_z`` is the radius of a ball holding the
        stacked neighbours' errors likewise (:func:`error_bounds`)."""
        if any_nonzero(obs.x_set):  # a model-error shape follows the estimates: never the same bits twice, no key
            return error_bounds(obs.x_cov, obs.z_cov, self.chi2_x, self.chi2_z, self.n, obs.x_set, obs.z_set)
        key = (
            obs.x_cov.shape,
            obs.x_cov.tobytes(),
            *(S.tobytes() for S in obs.z_cov),
            obs.x_set.tobytes(),
            *(P.tobytes() for P in obs.z_set),
        )
        hit = self._errs.get(key)
        if hit is not None:  # the filter's covariances converge, to a cycle of a few bit patterns (2 on the chain)
            return hit
        if len(self._errs) >= ERROR_BOUNDS_KEPT:  # bounded: the transient's values are never seen again
            self._errs.clear()
        hit = self._errs[key] = error_bounds(
            obs.x_cov, obs.z_cov, self.chi2_x, self.chi2_z, self.n, obs.x_set, obs.z_set
        )
        return hit

    def warm_up(self, obs: LocalObservation) -> None:
        """One solve at ``obs`` (the initial estimate), before the run starts.

        Without ``lmi_reuse`` the result is forgotten, so the run is the same as one without a
        warm-up. With ``lmi_reuse`` its certified solution is kept: it solves eq. 20 at the
        initial data, and tick 0 re-checks it at its own data like any other, so the first ticks
        (when every agent would otherwise solve the SDP at once) cost what later ones do. In real
        time with 24 links that start-up burst was the only source of deadline misses.
        """
        last, age, no_ff = self.last, self.age, self._no_ff_kept
        self.step(obs)
        if not self.params.lmi_reuse:
            self.last, self.age, self._no_ff_kept = last, age, no_ff

    # -- step ----------------------------------------------------------------------------
    def step(self, obs: LocalObservation) -> ControlDecision:
        x = np.asarray(obs.x_hat, dtype=float)
        zh = np.asarray(obs.z_hat, dtype=float)
        H = max(self.params.horizon, 1)
        # H + 1 rows, for the agent's law plan too (z_ahead): the first H are predict_neighbours(obs, H) (copies)
        ahead = predict_neighbours(obs, H + 1, self.neighbour_dims)
        self._ahead = (obs, self.neighbour_dims, ahead)
        z_pred = ahead[:H]
        E, r_z = self.error_bounds(obs)
        beta = self.beta(obs, z_pred, r_z)
        self._ball = (zh, r_z * r_z) if self.params.error_ball and self.p else None
        reused = self._reuse(x, beta, E)
        if reused is not None:
            sols, best, self.age = [reused], reused, self.age + 1
        else:
            sols, best = self._solve_eq20(x, beta, E, obs.solve_budget)
            self.age = 0
        if best is not None:
            self.last = best
        use = self.last  # this step's certified solution, else the last certified gains, else None
        shown = best or sols[-1]  # what the solver said this step (why it failed, if it did)
        if best is not None:
            status, detail = (STATUS_REUSED if reused is not None else STATUS_OPTIMAL), ""
        else:
            eig = f"{min(shown.lmi_min_eig):.3g}" if shown.lmi_min_eig else "n/a"
            status = STATUS_FALLBACK if use is not None else STATUS_NONE
            detail = f"LMI not certified: solver {shown.solver_status}, min eig {eig}"
            if reused is None and self._cut:
                detail += f"; {self._cut} more solves left out at the tick's deadline"
        u, plan, qp_status, qp_time, applied, margin, U, tau = self._input(x, zh, z_pred, use)
        budget = obs.solve_budget
        if (
            not margin >= 0.0
            and use is not None
            and self.lmi_no_ff is not None
            and (budget is None or sum(s.solve_time for s in sols) < budget)
        ):
            # The LMI guarantees u = F x + K z for each z, not one input for every z of the ball: none may exist
            # (measured: most of the uncertified steps). Eq. 20 with K = 0 gives a law that holds for every z.
            alt = self.lmi_no_ff.solve_with_headroom(x, use.alpha * use.beta, beta, float(self.params.lmi_headroom), E)
            sols = [*sols, alt]
            if alt.ok:
                r = self._input(x, zh, z_pred, alt)
                if r[5] >= 0.0:
                    self.last = use = best = alt
                    u, plan, qp_status, qp_time2, applied, margin, U, tau = r
                    qp_time += qp_time2
                    status, detail = STATUS_OPTIMAL, "no input certified with feed-forward: eq. 20 re-solved with K = 0"
                    shown = alt
        nan = np.nan
        cert = certificate(
            gamma=use.gamma if use else nan,
            Q=use.Q if use else np.full((self.n, self.n), nan),
            F=self.gains(use)[0] if use else np.full((self.m, self.n), nan),
            K=use.K if use else np.full((self.m, self.p), nan),
            alpha=(use or shown).alpha,
            beta=use.beta if use else beta,
            status=status,
            fallback=best is None,
            solver_status=shown.solver_status,
            lmi_min_eig=shown.lmi_min_eig or tuple(nan for _ in self.lmi.names),
            lmi_names=self.lmi.names,
            solve_time=sum(s.solve_time for s in sols) + qp_time,
            detail=detail,
            applied=applied,
            margin=margin,
            x_hat=x,
            z_hat=zh,
            chi2=self.chi2_x if E is not None else 0.0,
            z_radius=r_z,
            error_shape=np.zeros((self.n, self.n)) if E is None else E,
            containment_multiplier=use.containment_multiplier if use else 0.0,
            ball="error" if self._ball is not None else "beta",
        )
        decision = control_decision(u=u, certificate=cert, plan=plan, qp_status=qp_status)
        self._tick = _TickContext(x, use, tau, U, decision) if use is not None and self.qp is not None else None
        return decision

    def z_ahead(self, obs: LocalObservation, H: int, dims: tuple[int, ...]) -> Array:
        """``predict_neighbours(obs, H + 1, dims)[1:]``, from the last step's when it was of this ``obs`` (the same
        object), ``H`` and ``dims`` (the same copies of the same entries, ``tests/test_step_caches.py``)."""
        kept = self._ahead
        if kept is not None and kept[0] is obs and kept[1] == dims and len(kept[2]) == H + 1:
            return kept[2][1:]
        return predict_neighbours(obs, H + 1, dims)[1:]

    def iterate(
        self, obs: LocalObservation, plans: tuple[Array | None, ...], P: tuple[Array | None, ...]
    ) -> tuple[ControlDecision, bool]:
        """One cooperative iteration of this tick (:mod:`~rdlmpc.agents.cooperation`): ``(decision, moved)``.

        ``obs`` is this tick's observation with the neighbours' plans of the previous iterate in
        ``neighbour_plans`` (``plan[n] = x_j(k + n | k)``, as :func:`predict_neighbours` reads them);
        ``plans[b]`` those plans at ``n = 1..H`` ``(H, n_j)`` and ``P[b]`` the neighbour's terminal weight
        (None: not received). The certificate of the tick is kept (eq. 20 is not re-solved); the new
        iterate is the convex combination of the current plan and the neighbourhood optimum, and it
        replaces the current one only if its first input passes the exact check of (*) (the certified
        set of ``u_0`` is convex, so it does whenever both do). Otherwise the last iterate stays
        (``moved`` False).
        """
        ctx, nb = self._tick, self.neighbourhood
        if ctx is None or nb is None or self.qp is None:
            return (ctx.decision if ctx else ControlDecision(u=np.zeros(self.m))), False
        H = self.params.horizon
        z_pred = predict_neighbours(obs, H, self.neighbour_dims)
        P_own = self.gains(ctx.use)[1]
        U_bar = ctx.U
        X_own = rollout(self.nominal, ctx.x, U_bar, z_pred)[1:]
        z_next = predict_neighbours(obs, H + 1, self.neighbour_dims)[1:]  # held at the last entry if short
        X_bar, at = [X_own], 0
        for b, d in enumerate(self.neighbour_dims):
            X = plans[b] if b < len(plans) else None
            X_bar.append(X if X is not None and np.shape(X) == (H, d) else z_next[:, at : at + d])
            at += d
        hessian, linear, terminal = nb.cost(U_bar, tuple(X_bar), (P_own, *P), self.R)
        use = ctx.use
        qp = self.qp.solve_quadratic(
            ctx.x,
            hessian,
            linear,
            terminal,
            P_own,
            use.Q,
            self._cert_data(use, ctx.tau),
            lambda U: rollout(self.nominal, ctx.x, U, z_pred),
        )
        d = ctx.decision
        usable = qp.ok or (qp.status == "optimal_inaccurate" and all_finite(qp.u))
        if not usable:
            return d, False
        U = nb.weight * saturate(qp.u, self.u_max) + (1.0 - nb.weight) * U_bar
        u = saturate(U[0], self.u_max)
        margin = self.margin(use, ctx.x, u)
        if margin < 0.0 and self.params.certify_input != "off":
            return d, False
        cert = replace(
            d.certificate, applied=APPLIED_QP, margin=margin, solve_time=d.certificate.solve_time + qp.solve_time
        )
        d = ControlDecision(
            u=u, certificate=cert, plan=rollout(self.nominal, ctx.x, U, z_pred)[1:], qp_status=qp.status
        )
        self._tick = _TickContext(ctx.x, use, ctx.tau, U, d)
        return d, True

    def _solve_eq20(
        self, x: Array, beta: float, E: Array | None, budget: float | None = None
    ) -> tuple[list[LMICertificate], LMICertificate | None]:
        """Eq. 20 solved by the rules of the module docstring ("kappa and theta"): ``(every solve made, the one
        chosen or None)``. Young's ``theta`` comes from the last certified solution; ``kappa = alpha beta`` is the
        last certified one while it certifies (one solve), else it is chosen on the grid ``alpha_search``
        (:func:`choose_kappa`). ``budget`` (:attr:`~rdlmpc.agents.base.LocalObservation.solve_budget`): the solves
        after the first stop once those made took that many seconds (:attr:`_cut` says how many were left)."""
        rho = float(self.params.lmi_headroom)
        last = self.last
        theta = young_theta(last, beta, *THETA_RANGE) if last is not None and self.lmi.young else None
        grid = self.params.alpha_search or (self.params.alpha_beta,)
        if self.p == 0:
            grid = grid[:1]  # no neighbours: kappa is 0 whatever is asked (AgentLMI.solve)
        sols: list[LMICertificate] = []
        self._cut = 0

        def solve(form, k: float, young: bool = True) -> None:
            """One solve of ``form`` at ``kappa = k``, appended to ``sols``; none (counted in ``_cut``) once the
            solves made took ``budget``: the first is always made."""
            if sols and budget is not None and sum(s.solve_time for s in sols) >= budget:
                self._cut += 1
                return
            sols.append(form.solve_with_headroom(x, k, beta, rho, E, *((theta,) if young else ())))

        if last is not None and len(grid) > 1:
            kept = grid[int(np.argmin(np.abs(np.log(np.asarray(grid) / max(last.alpha * last.beta, 1e-300)))))]
            solve(self.lmi, kept)
            if sols[0].ok:
                self._no_ff_kept = False
                return sols, sols[0]
            if self._no_ff_kept and self.lmi_no_ff is not None:
                # the last certificate came from the K = 0 form below: that form at the kept kappa before the grids
                solve(self.lmi_no_ff, kept, young=False)
                if len(sols) > 1 and sols[1].ok:
                    return sols, sols[1]
            for k in grid:
                if k != kept:
                    solve(self.lmi, k)
        else:
            for k in grid:
                solve(self.lmi, k)
        best = choose_kappa(sols)  # failed solves are never chosen: those of the K = 0 form above among them
        self._no_ff_kept = False
        if best is None and self.lmi_no_ff is not None:
            # Young's block at this theta and K = 0 (KBM's exact input block) are two inner approximations of the
            # exact input bound a_h + b_h <= u_max,h; either solution certifies (docs/modelling.md, "When no
            # certificate exists at Young's theta: K = 0").
            made = len(sols)
            for k in grid:
                solve(self.lmi_no_ff, k, young=False)
            best = choose_kappa(sols[made:])
            self._no_ff_kept = best is not None
        return sols, best

    def _reuse(self, x: Array, beta: float, E: Array | None = None) -> LMICertificate | None:
        """The last certified solution if ``lmi_reuse`` is on and it certifies at this data, else None."""
        last = self.last
        max_age = self.params.lmi_max_age
        if not self.params.lmi_reuse or last is None or (max_age and self.age >= max_age):
            return None
        r = self.lmi.recheck(last, x, last.alpha * last.beta, beta, E)
        return r if r.ok else None

    def _input(
        self, x: Array, zh: Array, z_pred: Array, use: LMICertificate | None
    ) -> tuple[Array, Array, str, float, str, float, Array, Array]:
        """``(u, plan, qp_status, qp_solve_time, applied, margin, U, tau)``: the QP's first input if it satisfies (*)
        for every vertex and every ``||z||^2 <= beta`` (:func:`~rdlmpc.agents.certify.input_margin`), else the
        LMI law at the estimates, else zero when no certified gains exist; ``U`` ``(H, m)`` is the input plan
        and ``tau`` the multipliers of the certified-input constraint (what :meth:`iterate` starts from)."""
        tau = np.zeros(len(self.lmi.vertices))
        if use is None:  # no certified gains have ever existed: do nothing rather than guess
            return (
                saturate(np.zeros(self.m), self.u_max),
                np.zeros((0, self.n)),
                "",
                0.0,
                APPLIED_NONE,
                np.nan,
                np.zeros((0, self.m)),
                tau,
            )
        qp_status, qp_time = "", 0.0
        F, P = self.gains(use)
        u_law = saturate(F @ x + use.K @ zh, self.u_max)
        if self.qp is not None:
            if self.params.certify_input == "constraint":  # the multipliers exact at the law's input
                tau = self.certifier.multipliers(P, use.gamma, use.alpha, use.beta, x, u_law, self._ball)
            qp = self.qp.solve(x, z_pred, P, use.Q, self._cert_data(use, tau))
            qp_status, qp_time = qp.status, qp.solve_time
            # An inaccurate solve (the constrained QP is a small SDP) is applied only if the exact check
            # passes: the check, not the solver's status, is what certifies the input.
            usable = qp.ok or (
                self.params.certify_input != "off" and qp.status == "optimal_inaccurate" and all_finite(qp.u)
            )
            if usable:
                u = saturate(qp.u[0], self.u_max)
                margin = self.margin(use, x, u)
                if margin >= 0.0 or self.params.certify_input == "off":
                    return u, qp.x[1:], qp_status, qp_time, APPLIED_QP, margin, qp.u, tau
        plan, U = self._rollout(x, z_pred, use)
        return u_law, plan, qp_status, qp_time, APPLIED_LAW, self.margin(use, x, u_law), U, tau

    def margin(self, use: LMICertificate, x: Array, u: Array) -> float:
        """Margin of (*) at input ``u`` and estimate ``x`` for every vertex and ``||z||^2 <= beta`` (``>= 0``: holds);
        with ``certify_ball = "error"`` for every ``z`` of this tick's estimation-error ball instead."""
        return self.certifier.margin(self.gains(use)[1], use.gamma, use.alpha, use.beta, x, u, self._ball)

    def _cert_data(self, use: LMICertificate, tau: Array) -> tuple:
        """What the QP's certified-input constraint needs (:meth:`HorizonQP.solve`'s ``cert``)."""
        base = (use.gamma, use.alpha, use.beta, tau)
        return base if self._ball is None else (*base, self._ball)

    def gains(self, use: LMICertificate) -> tuple[Array, Array]:
        """``(F, P)`` of a solution: ``F = Y Q^-1`` (eq. 9) and the terminal weight ``P = gamma Q^-1``.

        Kept for the last solution (keyed by its bits): with ``lmi_reuse`` it is the same one for
        many steps, and both cost a LAPACK call each. The same arithmetic either way.
        """
        key = (float(use.gamma), use.Q.tobytes(), use.Y.tobytes())
        if self._gains_key != key:
            self._gains_key, self._gains = key, (use.F, use.gamma * np.linalg.inv(use.Q))
        return self._gains

    def _rollout(self, x: Array, z_pred: Array, use: LMICertificate) -> tuple[Array, Array]:
        """Nominal prediction under the LMI law, the plan sent when there is no QP solution, and its inputs."""
        H = self.params.horizon
        out = np.zeros((H, self.n))
        us = np.zeros((H, self.m))
        m = self.nominal
        F = self.gains(use)[0]
        for n in range(H):
            z = z_pred[n]
            u = saturate(F @ x + use.K @ z, self.u_max)
            x = m.A @ x + m.B @ u + m.D @ z
            out[n], us[n] = x, u
        return out, us


@dataclass
class _TickContext:
    """What :meth:`RDLMPCController.iterate` keeps between the iterates of one tick."""

    x: Array
    use: LMICertificate
    tau: Array
    U: Array
    decision: ControlDecision
