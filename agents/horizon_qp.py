"""The finite-horizon l1-regularised QP of Lasso-MPC (eq. 11-12), shared by RD-LMPC and D-MPC.

On the agent's nominal model with the neighbours' predicted states ``z_n`` as known inputs::

    min   sum_{n<H} ( x_n' M x_n + u_n' R u_n + ||S u_n||_1 ) + x_H' P x_H + w_T sigma
    s.t.  x_{n+1} = A x_n + B u_n + D z_n,   x_0 = x(k|k),   |u_n| <= u_max,
          || L_T x_H || <= 1 + sigma,  sigma >= 0                     (terminal set x' Q^-1 x <= 1)

``P`` and ``Q`` come from the agent's LMI each step (RD-LMPC) or are fixed (D-MPC, no
terminal set). The terminal set is softened with an exact-penalty slack so the QP is always
feasible; the LMI law remains the certified fallback.

**Condensed.** The states are eliminated: with ``U = [u_0; ...; u_{H-1}]`` and the free
response ``X_f = Phi x_0 + Psi W`` (``W`` the stacked ``w_n = D z_n``), ``X = [x_1; ...; x_H] =
X_f + Gamma U``. The quadratic part is then ``U' H_k U + 2 f_k' U`` (+ a constant) with
``H_k = H_0 + Gamma_H' P Gamma_H`` (``H_0`` the stage terms, fixed per agent, ``>= R``) and the
terminal set is ``||L_T (Gamma_H U + X_f,H)|| <= 1 + sigma``. The solver sees ``U`` (``H m``
variables) instead of ``U`` and every state, and the Clarabel solve is faster (docs/performance.md,
"The control step"). The solution is the same (the problem is strictly convex in ``U``): a test compares it
with the uncondensed problem transcribed from eq. 11-12 (``tests/test_qp_condensed.py``).

**Scaling.** Like the LMI, the problem is solved on ``x / s`` (``s = ||x(k|k)||``); the
quadratic terms are homogeneous, the l1 term is not, so it enters as ``||(S / s) u||_1``: an
exact rescaling (the objective is divided by ``s^2``). Every datum that reaches the solver is a
cvxpy Parameter (the factor ``L_k`` of ``H_k = L_k' L_k``, ``c_k = L_k^-T f_k``, the terminal-set
map), computed in numpy each step from the fixed ``Phi, Gamma, Psi``, so one DPP problem
(:func:`qp_problem`) serves every agent of the same shape. It is re-solved with Clarabel: from
its compiled form (``backend="fast"``, :mod:`~rdlmpc.agents.compiled`) or through
``problem.solve`` (``backend="cvxpy"``).

**Dense path** (``backend="fast"``, a separable Lasso weight, no certified input or its interval form):
the same data go first to :mod:`~rdlmpc.agents.denseqp` (DAQP on the QP without its terminal cone); its
answer is the QP's whenever its end state lies in the terminal set, which is checked here, else
Clarabel solves the whole problem (:meth:`HorizonQP._dense_solve`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array
from . import lapack
from .base import BACKENDS, frozen_maker
from .certinterval import CERT_SOC_MARGIN, fixed_rows, interval_ends
from .compiled import SOLVER_SETTINGS, ProblemCache, problem_key
from .denseqp import DenseLassoQP, separable_weights
from .lapack import sqrtm_psd
from .parametric import ParametricSolver
from .qpproblem import prediction_matrices, qp_problem

#: Clarabel settings of a QP with the certified-input constraint: iterative refinement on (its default).
CERT_SOLVER_SETTINGS: tuple[tuple[str, bool], ...] = (("iterative_refinement_enable", True),)


@dataclass(frozen=True)
class QPSolution:
    """``u`` ``(H, m)`` and predicted ``x`` ``(H + 1, n)`` in original coordinates."""

    ok: bool
    status: str
    u: Array
    x: Array
    solve_time: float


_qp_solution = frozen_maker(QPSolution)  # the dense path's solution, every step: without the dataclass's __init__


class HorizonQP:
    """Build once; :meth:`solve` per step.

    Parameters
    ----------
    model : AgentModel
        Nominal per-agent model.
    M, R : ndarray
        Stage weights.
    S : ndarray
        Lasso weight matrix of eq. 12, shape ``(q, m)``; zeros switch the l1 term off.
    u_max : ndarray
        Input bound.
    horizon : int
        ``H >= 1``.
    terminal_set : bool
        Whether to include the (soft) terminal set.
    terminal_penalty : float
        ``w_T``, the exact-penalty weight of the terminal-set slack (normalised units).
    backend : str
        ``fast`` (the dense path of :mod:`~rdlmpc.agents.denseqp` where the structure allows, else the
        compiled problem, Clarabel called directly) or ``cvxpy`` (``problem.solve``, Clarabel); same formulation.
    cache : ProblemCache, optional
        Where the compiled problem is found or put (shared by agents of the same shape).
    """

    def __init__(
        self,
        model: AgentModel,
        M: Array,
        R: Array,
        S: Array,
        u_max: Array,
        horizon: int,
        *,
        terminal_set: bool = True,
        terminal_penalty: float = 1e4,
        backend: str = "fast",
        cache: ProblemCache | None = None,
        certify: tuple[AgentModel, ...] = (),
        cert_form: str = "sdp",
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"HorizonQP.backend: expected one of {list(BACKENDS)}, got {backend!r}")
        if horizon < 1:
            raise ValueError(f"HorizonQP.horizon: must be >= 1, got {horizon}")
        n, m = model.B.shape
        p = model.D.shape[1]
        H = horizon
        self.n, self.m, self.p, self.H = n, m, p, H
        self.model = model
        self.u_max = np.asarray(u_max, dtype=float)
        self.terminal_set = terminal_set
        S = np.atleast_2d(np.asarray(S, dtype=float))
        self._S_value = S
        structure = {
            "n": n,
            "m": m,
            "q": S.shape[0],
            "H": H,
            "lasso": bool(S.any()),
            "terminal_set": terminal_set,
            "terminal_penalty": terminal_penalty,
        }
        if certify:  # (*) at u_0 as a constraint, for these vertices (qp_problem)
            if cert_form == "soc" and m == 1:
                cert_form = "interval"  # the same set, as two linear constraints
            structure.update(cert_vertices=len(certify), p=p, cert_form=cert_form)
        self.cert_form = cert_form
        self._soc_key: tuple | None = None
        self._factor_key: bytes | None = None
        self._factor: tuple[Array, Array] = (np.zeros(0), np.zeros(0))
        self._soc: list[tuple[Array, ...]] = []
        self._ivl_key: bytes | None = None
        self._ivl: tuple = ()
        self._cert = tuple((v.A, v.B, v.D) for v in certify)
        self._M, self._R_half = np.asarray(M, dtype=float), sqrtm_psd(R)
        # The certified-input cones are badly scaled near the origin (the certified set of u_0 can be a
        # sliver): without iterative refinement Clarabel reports solver errors there (docs/performance.md
        # has the count), so these problems keep Clarabel's default.
        settings = CERT_SOLVER_SETTINGS if certify and cert_form != "interval" else SOLVER_SETTINGS
        self.solver = ParametricSolver(
            problem_key("qp", {**structure, "settings": settings}, qp_problem),
            lambda: qp_problem(**structure),
            backend,
            cache,
            settings,
        )
        self.backend = backend
        # The dense path (agents/denseqp.py): the QP without the terminal cone, by DAQP, where its structure allows
        # (a separable Lasso term; no certified input, or its interval form); Clarabel when the cone does not hold
        weights = separable_weights(S, m)
        # H_k >= I (x) R (its other terms are PSD): a floor on its eigenvalues for the dense path's split
        r_floor = float(lapack.eigvalsh(self._R_half.T @ self._R_half)[0])
        self._dense = (
            DenseLassoQP(H, m, weights, interval=bool(certify) and cert_form == "interval", floor=r_floor)
            if backend == "fast" and weights is not None and (not certify or cert_form == "interval")
            else None
        )
        # Fixed per agent: the prediction matrices and the stage part of the Hessian.
        self.Phi, self.Gamma, self.Psi = prediction_matrices(model.A, model.B, H)
        self._GH = self.Gamma[(H - 1) * n :]  # x_H = ... + Gamma_H U
        Mh, Rh = sqrtm_psd(M), sqrtm_psd(R)
        Ms = Mh.T @ Mh
        Wm = np.kron(np.eye(H), Ms)
        Wm[(H - 1) * n :, (H - 1) * n :] = 0.0  # x_H is weighted by P, per step
        # Wm: the stage weights on X = [x_1..x_H] (x_0's term is a constant)
        self._H0 = self.Gamma.T @ Wm @ self.Gamma + np.kron(np.eye(H), Rh.T @ Rh)
        self._GtW = self.Gamma.T @ Wm  # f = Gamma' Wm Xf + Gamma_H' P Xf_H
        self._PsiD = self.Psi @ np.kron(np.eye(H), model.D) if p else None  # Psi W = PsiD z (W = D z_n stacked)
        self._pq_key: tuple[bytes, bytes | None] | None = None
        self._pq: tuple = ()

    def _soc_values(
        self,
        P: Array,
        G: Array,
        x: Array,
        s0: float,
        ag: float,
        beta: float,
        tau: Array,
        ball: tuple[Array, float] | None = None,
    ) -> dict[str, Array]:
        """The ``soc`` form's data (:func:`qp_problem`) at fixed multipliers ``tau`` (normalised coordinates).

        ``ball = (z_c, rho)``: (*) on ``||z - z_c||^2 <= rho`` instead of ``||z||^2 <= beta``
        (:mod:`~rdlmpc.agents.certify`): the constant parts become ``G (A x + D z_c)`` and
        ``W^.5 (D'P (A x + D z_c) - ag z_c)``, the right-hand side ``s0 + ag ||z_c||^2 - tau rho``."""
        out: dict[str, Array] = {}
        for l, (T, c) in enumerate(self._soc_cones(P, G, x, s0, ag, beta, tau, ball)):
            out[f"cert_T_{l}"], out[f"cert_c_{l}"] = T, c
        return out

    def _soc_cones(
        self,
        P: Array,
        G: Array,
        x: Array,
        s0: float,
        ag: float,
        beta: float,
        tau: Array,
        ball: tuple[Array, float] | None = None,
    ) -> list[tuple[Array, Array]]:
        """:meth:`_soc_values` as ``(cert_T_l, cert_c_l)`` in vertex order."""
        n, m, p = self.n, self.m, self.p
        out: list[tuple[Array, Array, float]] = []
        if ball is not None and p:
            zc, beta = np.asarray(ball[0], dtype=float), float(ball[1])
            s0 = s0 + ag * float(zc @ zc)
        for l, (GB, GA, lam, V, DPB, DPA) in enumerate(self._soc_fixed(P, G, ag)):
            T = np.zeros((n + m + p, m))
            c = np.zeros(n + m + p)
            T[:n], c[:n] = GB, GA @ x
            T[n : n + m] = self._R_half
            t = 0.0
            if p:
                t = max(float(tau[l]), float(lam[-1]) * (1 + 1e-9) + 1e-300, 0.0)  # an admissible multiplier
                Wh = (V / np.sqrt(t - lam)) @ V.T  # (tau I - H)^-1/2
                if ball is None:
                    T[n + m :], c[n + m :] = Wh @ DPB, Wh @ (DPA @ x)
                else:  # D'P D z_c - ag z_c = V diag(lam) V' z_c (lam: D'PD's eigenvalues shifted by -ag)
                    c[:n] += G @ (self._cert[l][2] @ zc)
                    T[n + m :], c[n + m :] = Wh @ DPB, Wh @ (DPA @ x + (V * lam) @ (V.T @ zc))
            # divided by the right-hand side, so the cone is ||.|| <= 1 whatever the scale; no room left
            # (an empty set) becomes an infeasible cone, and the law is applied
            out.append((T, c, max(np.sqrt(max(0.0, s0 - t * beta - CERT_SOC_MARGIN)), 1e-300)))
        with np.errstate(over="ignore"):  # r = 1e-300 (no room): inf entries, an empty set downstream
            return [(T / r, c / r) for T, c, r in out]

    def _interval(
        self,
        P: Array,
        G: Array,
        x: Array,
        s0: float,
        ag: float,
        beta: float,
        tau: Array,
        ball: tuple[Array, float] | None = None,
    ) -> tuple[float, float]:
        """:func:`~rdlmpc.agents.certinterval.interval_of` of :meth:`_soc_cones` (one input), each cone
        ``||T u + c|| <= r`` as its quadratic ``A u^2 + 2 B u + C <= 0`` in closed form, all vertices at once,
        without forming ``T`` and ``c``: the ``W^.5`` rows enter through ``V' D'P B`` and ``V' D'P (A x + ...)`` in
        the eigenbasis of ``D'PD - ag I``, where ``W`` is diagonal. The same set (``tests/test_certify.py`` holds
        the ends to :meth:`_soc_cones`'); no room (``r^2 <= 0``) or a non-finite term: empty (``lo > hi``)."""
        GB, GA, GD, lam0, Vt, yB, YA, R, rows = self._interval_fixed(P, G)
        gc, yc = GA @ x, YA @ x  # (L, n), (L, p)
        lam = lam0 - ag
        if ball is not None and self.p:
            zc, beta = np.asarray(ball[0], dtype=float), float(ball[1])
            s0 = s0 + ag * float(zc @ zc)
            gc = gc + GD @ zc
            yc = yc + lam * (Vt @ zc)
        return interval_ends(GB, gc, yB, yc, lam, np.asarray(tau, dtype=float), R, s0, beta, rows)

    def _interval_fixed(self, P: Array, G: Array) -> tuple:
        """:meth:`_interval`'s terms of ``P`` alone, stacked over the vertices: ``G B`` (L, n), ``G A`` (L, n, n),
        ``G D`` (L, n, p), the eigenvalues ``Lambda_0`` (L, p) and ``V'`` of ``D'PD``, ``V' D'P B`` (L, p),
        ``V' D'P A`` (L, p, n), ``||R^.5||^2`` and :func:`~rdlmpc.agents.certinterval.fixed_rows` of ``G B`` and
        ``V' D'P B``; kept for the last ``P`` (with ``lmi_reuse``, many steps)."""
        key = P.tobytes()
        if key != self._ivl_key:
            rows = self._soc_fixed(P, G, 0.0)
            L, n, p = len(rows), self.n, self.p
            GB = np.array([r[0][:, 0] for r in rows])
            GA = np.array([r[1] for r in rows])
            GD = np.array([G @ D for _, _, D in self._cert]) if p else np.zeros((L, n, 0))
            lam0 = np.array([r[2] for r in rows]).reshape(L, p)
            Vt = np.array([r[3].T for r in rows]).reshape(L, p, p)
            yB = np.array([r[3].T @ r[4][:, 0] for r in rows]).reshape(L, p) if p else np.zeros((L, 0))
            YA = np.array([r[3].T @ r[5] for r in rows]).reshape(L, p, n) if p else np.zeros((L, 0, n))
            R = float(self._R_half[:, 0] @ self._R_half[:, 0])
            self._ivl_key, self._ivl = key, (GB, GA, GD, lam0, Vt, yB, YA, R, fixed_rows(GB, yB))
        return self._ivl

    def _soc_fixed(self, P: Array, G: Array, ag: float) -> list[tuple[Array, ...]]:
        """Per vertex ``(G B, G A, Lambda, V, D'P B, D'P A)`` with ``V Lambda V' = D'P D - ag I``. Everything but
        the shift ``-ag`` is kept for the last ``P`` (with ``lmi_reuse`` the same for many steps, while
        ``alpha`` changes with ``beta`` every step)."""
        key = P.tobytes()
        if key != self._soc_key:
            rows = []
            for A, B, D in self._cert:
                lam = V = DPB = DPA = np.zeros(0)
                if self.p:
                    DP = D.T @ P
                    lam, V = np.linalg.eigh(DP @ D)
                    DPB, DPA = DP @ B, DP @ A
                rows.append((G @ B, G @ A, lam, V, DPB, DPA))
            self._soc_key, self._soc = key, rows
        return [(GB, GA, lam - ag, V, DPB, DPA) for GB, GA, lam, V, DPB, DPA in self._soc]

    def _cert_factor(self, P: Array) -> tuple[Array, Array]:
        """``(Pn, G)``: ``Pn = (P + P')/2`` and ``G' G = Pn`` (upper Cholesky factor), kept for the last ``P``
        (keyed by its bits; with ``lmi_reuse`` the same for many steps)."""
        key = P.tobytes()
        if key != self._factor_key:
            Pn = 0.5 * (P + P.T)
            self._factor_key, self._factor = key, (Pn, lapack.cholesky(Pn).T)
        return self._factor

    def _terminal(self, P: Array, Q: Array | None) -> tuple[Array, Array, Array | None, Array | None]:
        """What depends on ``(P, Q)`` alone: the transposed Cholesky factor ``L_c'`` of ``H_k``, the map
        ``C_f = L_c^-1 [Gamma' W_m + Gamma_H' P E_H]`` from the free response ``X_f`` to the cost
        offset ``c = L_c^-1 f``, the terminal set's ``L_T`` (``L_T' L_T = Q^-1``) and ``L_T Gamma_H``.

        Kept for the last ``(P, Q)`` seen: with ``lmi_reuse`` they stay the same for many steps.
        The same arithmetic either way, so a step's result does not depend on what came before.
        """
        key = (P.tobytes(), None if Q is None else Q.tobytes())
        if self._pq_key != key:
            Pn = 0.5 * (P + P.T)  # x' P x is scale-free
            GH = self._GH
            Hk = self._H0 + GH.T @ Pn @ GH
            Lc = np.linalg.cholesky(0.5 * (Hk + Hk.T))  # Hk = Lc Lc', Hk >= R > 0
            Mf = self._GtW.copy()
            Mf[:, -self.n :] += GH.T @ Pn
            Cf = np.linalg.solve(Lc, Mf)
            L_T = L_T_GH = None
            if self.terminal_set and Q is not None:
                Qi = np.linalg.inv(0.5 * (Q + Q.T))
                L_T = np.linalg.cholesky(0.5 * (Qi + Qi.T)).T
                L_T_GH = L_T @ GH
            self._pq_key, self._pq = key, (np.ascontiguousarray(Lc.T), Cf, L_T, L_T_GH)
        return self._pq

    def solve(
        self,
        x0: Array,
        z: Array,
        P: Array,
        Q: Array | None = None,
        cert: tuple[float, float, float, Array] | None = None,
    ) -> QPSolution:
        """Solve from ``x0`` with neighbour predictions ``z`` ``(H, p)``, terminal ``P`` and set ``Q``.

        ``cert = (gamma, alpha, beta, tau)`` of the certificate whose (*) ``u_0`` must satisfy (required
        when the QP was built with ``certify``; ``tau`` per vertex, used by the ``soc`` form); ``P`` is its
        ``gamma Q^-1``. A fifth entry ``(z_c, rho)`` (``soc``/interval form only) certifies on the ball
        ``||z - z_c||^2 <= rho`` instead of ``||z||^2 <= beta``.
        """
        x0 = np.asarray(x0, dtype=float)
        s = max(lapack.norm(x0), 1e-12)
        H, n = self.H, self.n
        x0n = x0 / s
        Xf = self.Phi @ x0n  # free response, normalised: Phi x0 + Psi W, W the stacked D z_n
        if self._PsiD is not None:
            Xf += self._PsiD @ (np.asarray(z, dtype=float).reshape(H * self.p) / s)
        Xf_H = Xf[(H - 1) * n :]
        if self.terminal_set and Q is None:
            raise ValueError("HorizonQP.solve: this QP has a terminal set, so Q is required")
        LcT, Cf, L_T, L_T_GH = self._terminal(P, Q)
        values = {"cost_factor": LcT, "cost_offset": Cf @ Xf}  # ||Lc' U + Lc^-1 f||^2
        if self.terminal_set:
            values["terminal_set_map"] = s * L_T_GH
            values["terminal_set_offset"] = s * (L_T @ Xf_H)
        return self._solve(
            values, s, x0n, P, cert, lambda U: np.concatenate((x0n[None, :], (Xf + self.Gamma @ U).reshape(H, n)))
        )

    def solve_quadratic(
        self,
        x0: Array,
        hessian: Array,
        linear: Array,
        terminal: tuple[Array, Array] | None,
        P: Array,
        Q: Array | None,
        cert: tuple[float, float, float, Array] | None,
        states: Callable[[Array], Array],
    ) -> QPSolution:
        """The same constraints (bounds, terminal set, certified ``u_0``) under another quadratic cost.

        The cost is ``U' hessian U + 2 linear' U`` (+ the Lasso term) and the terminal state is
        ``x_H = T_0 + T_1 U`` with ``terminal = (T_0, T_1)``, all in *original* coordinates;
        ``states(U)`` gives the predicted ``x_0..x_H`` ``(H + 1, n)`` of an input plan (original
        coordinates). Used by the cooperative iterations (:mod:`~rdlmpc.agents.cooperation`), whose
        cost is the neighbourhood's. ``P`` is the certificate's ``gamma Q^-1`` (for the certified-input
        constraint only).
        """
        x0 = np.asarray(x0, dtype=float)
        s = max(lapack.norm(x0), 1e-12)
        x0n = x0 / s
        Hs = 0.5 * (hessian + hessian.T)
        Lc = np.linalg.cholesky(Hs)  # >= I (x) R > 0
        # on U / s the cost is divided by s^2: the Hessian is unchanged, the linear term divided by s
        values = {"cost_factor": np.ascontiguousarray(Lc.T), "cost_offset": np.linalg.solve(Lc, linear / s)}
        if self.terminal_set:
            if Q is None or terminal is None:
                raise ValueError(
                    "HorizonQP.solve_quadratic: this QP has a terminal set, so Q and terminal are required"
                )
            L_T = self._terminal(P, Q)[2]
            values["terminal_set_map"] = s * (L_T @ terminal[1])  # x_H = T_0 + s T_1 (U / s)
            values["terminal_set_offset"] = L_T @ terminal[0]
        H, m = self.H, self.m
        return self._solve(values, s, x0n, P, cert, lambda U: states((U * s).reshape(H, m)) / s)

    def _solve(
        self,
        values: dict[str, Array],
        s: float,
        x0n: Array,
        P: Array,
        cert: tuple[float, float, float, Array] | None,
        states,
    ) -> QPSolution:
        """Add the data common to every cost (Lasso weight, bounds, certified ``u_0``) and solve."""
        H, n, m = self.H, self.n, self.m
        values["u_max"] = self.u_max / s
        if self._cert:
            if cert is None:
                raise ValueError("HorizonQP.solve: this QP certifies its first input, so cert is required")
            gamma, alpha, beta, tau, *rest = cert
            # all homogeneous of degree 2 in (x, u, z): on x / s, beta / s^2 and alpha gamma, P unchanged
            ball = rest[0] if rest else None  # (z_c, rho): (*) on the shifted ball, z_c / s and rho / s^2
            if ball is not None:
                if self.cert_form not in ("interval", "soc"):
                    raise ValueError("HorizonQP: a shifted certification ball needs the soc (or interval) form")
                ball = (np.asarray(ball[0], dtype=float) / s, float(ball[1]) / s**2)
            Pn, G = self._cert_factor(np.asarray(P, dtype=float))  # G' G = P
            s0 = (1.0 - alpha * beta) * float(x0n @ Pn @ x0n) - float(x0n @ self._M @ x0n)
            if self.cert_form == "interval":
                lo, hi = self._interval(Pn, G, x0n, s0, alpha * gamma, beta / s**2, np.asarray(tau, dtype=float), ball)
                if not lo <= hi:  # no certified input at these multipliers: the law is applied
                    return QPSolution(False, "infeasible", np.full((H, m), np.nan), np.full((H + 1, n), np.nan), 0.0)
                values.update(cert_lo=lo, cert_hi=hi)
            elif self.cert_form == "soc":
                values.update(self._soc_values(Pn, G, x0n, s0, alpha * gamma, beta / s**2, np.asarray(tau), ball))
            else:
                values.update(R_half=self._R_half, cert_ag=alpha * gamma, cert_beta=beta / s**2, cert_s0=s0)
                for l, (A, B, D) in enumerate(self._cert):
                    values[f"cert_GB_{l}"] = G @ B
                    values[f"cert_Gc_{l}"] = G @ (A @ x0n)
                    if self.p:
                        values[f"cert_GD_{l}"] = G @ D
        if self._dense is not None:
            dense = self._dense_solve(values, s, states)
            if dense is not None:
                return dense
        values["lasso_weight"] = self._S_value / s  # Clarabel's alone: the dense path takes the weights per input
        res = self.solver.solve(values)
        status, t, val = res.status, res.solve_time, res.values
        if res.failed or val is None or status not in ("optimal", "optimal_inaccurate"):
            return QPSolution(False, status, np.full((H, m), np.nan), np.full((H + 1, n), np.nan), t)
        U = np.asarray(val["U"], dtype=float)
        return QPSolution(status == "optimal", status, U.reshape(H, m) * s, states(U) * s, t)

    def _dense_solve(self, values: dict[str, Array], s: float, states) -> QPSolution | None:
        """The QP by the dense path (:mod:`~rdlmpc.agents.denseqp`): its solution when the relaxation's minimiser
        lies in the terminal set (then it is the QP's) or the relaxation is infeasible (then so is the QP);
        None when Clarabel must solve the whole problem (the terminal set cut it off, or DAQP failed)."""
        H, n, m = self.H, self.n, self.m
        status, U, t = self._dense.solve(
            values["cost_factor"],
            values["cost_offset"],
            s,
            values["u_max"],
            values.get("cert_lo", -np.inf),
            values.get("cert_hi", np.inf),
        )
        if status == "infeasible":
            return QPSolution(False, status, np.full((H, m), np.nan), np.full((H + 1, n), np.nan), t)
        if U is None:
            return None
        if self.terminal_set:
            r = values["terminal_set_map"] @ U + values["terminal_set_offset"]
            if not float(r @ r) <= 1.0:
                return None
        return _qp_solution(ok=True, status=status, u=U.reshape(H, m) * s, x=states(U) * s, solve_time=t)
