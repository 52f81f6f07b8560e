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

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..plant.system import AgentModel, Array
from . import lapack
from .base import BACKENDS
from .compiled import SOLVER_SETTINGS, ProblemCache, problem_key
from .denseqp import DenseLassoQP, separable_weights
from .lapack import ROW_SUM_MAX, row_sum, sqrtm_psd
from .parametric import ParametricSolver

if TYPE_CHECKING:
    import cvxpy as cp


#: ``np.sum`` and ``np.max`` without their dispatch layer (the same reductions, the same values)
_add, _max = np.add.reduce, np.maximum.reduce
#: Room left in the ``soc`` form's right-hand side (normalised units, like the LMI's 1e-7), so that the
#: exact check of (*) passes with the solver's tolerance (1e-8) to spare.
CERT_SOC_MARGIN = 1e-7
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


def qp_problem(n: int, m: int, q: int, H: int, lasso: bool, terminal_set: bool, terminal_penalty: float,
               cert_vertices: int = 0, p: int = 0, cert_margin: float = 1e-7, cert_form: str = "sdp") -> cp.Problem:
    """The condensed Lasso QP (module docstring) as one DPP cvxpy problem.

    Long, as a problem's statement is best read whole: one Parameter or constraint per line,
    in the order of the module docstring's formulation.

    Parameters: ``cost_factor`` ``L`` (Hm, Hm) and ``cost_offset`` ``c`` (Hm) with
    ``||L U + c||^2 = U' H_k U + 2 f_k' U + const``; ``lasso_weight`` (q, m); ``u_max`` (m);
    ``terminal_set_map`` (n, Hm) and ``terminal_set_offset`` (n). Variables: ``U`` (Hm), stacked
    ``[u_0; ...; u_{H-1}]``, and with the terminal set ``terminal_slack``.

    With ``cert_vertices = L > 0`` the first input ``u = u_0`` must satisfy (*) of the math notes for
    every vertex and every ``||z||^2 <= beta`` (``docs/modelling.md``, "Certified applied input"): per
    vertex ``l``, with a multiplier ``tau_l >= 0`` (S-procedure, lossless for one ball) and ``G' G = P``
    (the Schur complement of the identity blocks is the S-lemma condition, ``docs/modelling.md``)::

        [ (ag + tau_l) I   0                 (G D_l)'              0         ]
        [ 0                s0 - tau_l beta   (G (A_l x + B_l u))'  (R^.5 u)' ]  >= cert_margin I
        [ G D_l            G (A_l x + B_l u) I                     0         ]
        [ 0                R^.5 u            0                     I         ]

    ``ag = alpha gamma``, ``s0 = (1 - alpha beta) x'Px - x'Mx``; Parameters ``cert_GD_l`` (n, p),
    ``cert_GB_l`` (n, m), ``cert_Gc_l`` (n) (``G A_l x``), ``cert_s0``, ``cert_ag``, ``cert_beta``, ``R_half``.

    ``cert_form = "soc"``: the multipliers are fixed beforehand (``tau_l``, from the exact dual at the LMI
    law's input), and the Schur complement of the block above with respect to its ``z`` rows is a
    second-order cone in ``u`` alone, an inner approximation of the certified set, exact at the optimal
    ``tau_l`` (``docs/modelling.md``)::

        || cert_c_l + cert_T_l u || <= cert_rhs_l,   cert_T_l = [G B_l; R^.5; W_l^.5 D_l'P B_l],
        cert_c_l = [G A_l x; 0; W_l^.5 D_l'P A_l x],  W_l = (tau_l I - D_l'P D_l + alpha gamma I)^-1,
        cert_rhs_l = sqrt(max(0, s0 - tau_l beta - cert_margin))

    ``cert_form = "interval"`` (one input, ``m = 1``): the same cones are intervals of ``u``, intersected over
    the vertices in numpy: two linear constraints ``cert_lo <= u_0 <= cert_hi``, the same set, no cone.
    (Moving ``D'PD`` into the data and ``||G c||^2 + ||R^.5 u||^2`` into a second-order cone gives a
    ``(p + 1)`` block instead: faster, but its input fails the exact check far more often, so this form
    is kept.)
    """
    import cvxpy as cp

    Hm = H * m
    L = cp.Parameter((Hm, Hm), name="cost_factor")
    c = cp.Parameter(Hm, name="cost_offset")
    S = cp.Parameter((q, m), name="lasso_weight")
    umax = cp.Parameter(m, nonneg=True, name="u_max")
    U = cp.Variable(Hm, name="U")
    cost = cp.sum_squares(L @ U + c)
    # |u_n| <= u_max as two linear inequalities: cp.abs would add H m epigraph variables and
    # 3 H m rows for the same set (a fifth of the Clarabel solve time).
    tile = np.kron(np.ones((H, 1)), np.eye(m))  # U-shaped copy of u_max
    cons = [U <= tile @ umax, -U <= tile @ umax]
    if lasso:
        for k in range(H):
            cost += cp.norm1(S @ U[k * m:(k + 1) * m])
    if terminal_set:
        G = cp.Parameter((n, Hm), name="terminal_set_map")
        d = cp.Parameter(n, name="terminal_set_offset")
        slack = cp.Variable(nonneg=True, name="terminal_slack")
        cons.append(cp.norm(G @ U + d, 2) <= 1 + slack)
        cost += terminal_penalty * slack
    if cert_vertices and cert_form == "interval":
        lo = cp.Parameter(name="cert_lo")
        hi = cp.Parameter(name="cert_hi")
        cons += [U[0] >= lo, U[0] <= hi]
    elif cert_vertices and cert_form == "soc":
        for l in range(cert_vertices):
            T = cp.Parameter((n + m + p, m), name=f"cert_T_{l}")
            c0 = cp.Parameter(n + m + p, name=f"cert_c_{l}")
            cons.append(cp.norm(c0 + T @ U[:m], 2) <= 1.0)
    elif cert_vertices:
        u0 = cp.reshape(U[:m], (m, 1), order="F")
        Rh = cp.Parameter((m, m), name="R_half")
        s0 = cp.Parameter(name="cert_s0")
        ag = cp.Parameter(nonneg=True, name="cert_ag")
        bt = cp.Parameter(nonneg=True, name="cert_beta")
        taus = cp.Variable(cert_vertices, nonneg=True, name="cert_multiplier")
        for l in range(cert_vertices):
            GB = cp.Parameter((n, m), name=f"cert_GB_{l}")
            Gc = cp.Parameter(n, name=f"cert_Gc_{l}")
            top = cp.reshape(s0 - taus[l] * bt, (1, 1), order="F")
            Gx = cp.reshape(Gc, (n, 1), order="F") + GB @ u0
            Ru = Rh @ u0
            if p:
                GD = cp.Parameter((n, p), name=f"cert_GD_{l}")
                zz = (ag + taus[l]) * np.eye(p)
                blk = cp.bmat([[zz, np.zeros((p, 1)), GD.T, np.zeros((p, m))],
                               [np.zeros((1, p)), top, Gx.T, Ru.T],
                               [GD, Gx, np.eye(n), np.zeros((n, m))],
                               [np.zeros((m, p)), Ru, np.zeros((m, n)), np.eye(m)]])
            else:  # no neighbours: (*) is the decrease condition at u, no z and no multiplier
                blk = cp.bmat([[top, Gx.T, Ru.T], [Gx, np.eye(n), np.zeros((n, m))], [Ru, np.zeros((m, n)), np.eye(m)]])
            cons.append(0.5 * (blk + blk.T) >> cert_margin * np.eye(blk.shape[0]))
    problem = cp.Problem(cp.Minimize(cost), cons)
    if not problem.is_dpp():
        raise AssertionError("HorizonQP: the problem is not DPP")
    return problem


def prediction_matrices(A: Array, B: Array, H: int) -> tuple[Array, Array, Array]:
    """``Phi`` (Hn, n), ``Gamma`` (Hn, Hm), ``Psi`` (Hn, Hn) with ``X = Phi x_0 + Gamma U + Psi W``.

    ``X = [x_1; ...; x_H]`` for ``x_{k+1} = A x_k + B u_k + w_k``: block ``(k, j)`` of ``Gamma``
    is ``A^(k-j) B`` for ``j <= k`` (rows ``k = 0..H-1`` hold ``x_{k+1}``), of ``Psi`` ``A^(k-j)``.
    """
    n, m = B.shape
    powers = [np.eye(n)]
    for _ in range(H):
        powers.append(A @ powers[-1])
    Phi = np.vstack(powers[1:])
    Gamma = np.zeros((H * n, H * m))
    Psi = np.zeros((H * n, H * n))
    for k in range(H):
        for j in range(k + 1):
            Gamma[k * n:(k + 1) * n, j * m:(j + 1) * m] = powers[k - j] @ B
            Psi[k * n:(k + 1) * n, j * n:(j + 1) * n] = powers[k - j]
    return Phi, Gamma, Psi


def _interval(cones: dict[str, Array]) -> tuple[float, float]:
    """``[lo, hi]``: the ``u`` (one input) with ``||c_l + T_l u|| <= 1`` for every vertex ``l`` (``lo > hi``: none)."""
    return _interval_of([(T, cones["cert_c_" + key[len("cert_T_"):]]) for key, T in cones.items()
                         if key.startswith("cert_T_")])


def _interval_of(cones: list[tuple[Array, Array]]) -> tuple[float, float]:
    """:func:`_interval` of the cones ``(T_l, c_l)`` in vertex order."""
    lo, hi = -np.inf, np.inf
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries of a near-empty cone: inf, then empty
        for T, c in cones:
            if not (np.isfinite(T).all() and np.isfinite(c).all()):  # a cone with no room (rhs 0): empty
                return np.inf, -np.inf
            t = T[:, 0]
            a, b, cc = float(t @ t), float(t @ c), float(c @ c) - 1.0  # a u^2 + 2 b u + cc <= 0, a >= R > 0
            disc = b * b - a * cc
            if not disc >= 0:
                return np.inf, -np.inf
            r = np.sqrt(disc)
            lo, hi = max(lo, (-b - r) / a), min(hi, (-b + r) / a)
    return lo, hi


def _interval_ends(GB: Array, gc: Array, yB: Array, yc: Array, lam: Array, tau: Array, R: float, s0: float,
                   beta: float) -> tuple[float, float]:
    """The ends of :meth:`HorizonQP._interval` from its stacked terms (``lam`` the eigenvalues of ``D'PD - ag I``
    per vertex, ``tau`` the multipliers asked for): by :func:`_interval_ends_scalar` on the chain's sizes (a few
    numbers per vertex, where numpy's per-call cost is most of the time; the same operations in the same order,
    so the same bits, ``tests/test_certify.py``), else, or when that meets a division by zero, by
    :func:`_interval_ends_array`."""
    L, n = GB.shape
    if n <= SCALAR_ROW and lam.shape[1] <= SCALAR_ROW and 0 < L <= SCALAR_VERTICES:
        try:
            return _interval_ends_scalar(GB.tolist(), gc.tolist(), yB.tolist(), yc.tolist(), lam.tolist(),
                                         tau.tolist(), float(R), float(s0), float(beta))
        except (ZeroDivisionError, OverflowError, ValueError):
            pass
    return _interval_ends_array(GB, gc, yB, yc, lam, tau, R, s0, beta)


#: The scalar path of :func:`_interval_ends`: rows (states, neighbour states) of at most this many entries
#: (:func:`~rdlmpc.agents.lapack.row_sum`'s limit) ...
SCALAR_ROW = ROW_SUM_MAX
#: ... and at most this many vertices.
SCALAR_VERTICES = 16


def _interval_ends_scalar(GB: list, gc: list, yB: list, yc: list, lam: list, tau: list, R: float, s0: float,
                          beta: float) -> tuple[float, float]:
    """:func:`_interval_ends_array` on Python floats, entry by entry (``np.maximum`` as ``a if a >= b or a != a
    else b``, which also carries NaN). Raises on a division by zero or a non-finite end (numpy's inf or NaN
    there): the caller then runs the array version."""
    lo, hi = -np.inf, np.inf
    fin = math.isfinite
    for l in range(len(GB)):
        g, c, y, yl, ll = GB[l], gc[l], yB[l], yc[l], lam[l]
        if ll:
            a = ll[-1] * (1 + 1e-9) + 1e-300
            t = tau[l]
            t = t if t >= a or t != t else a
            t = t if t >= 0.0 or t != t else 0.0  # an admissible multiplier
        else:
            t = 0.0
        dl = [t - e for e in ll]
        rr = s0 - t * beta - CERT_SOC_MARGIN
        A = row_sum([a * a for a in g]) + R + row_sum([a * a / e for a, e in zip(y, dl)])
        B = row_sum([a * b for a, b in zip(g, c)]) + row_sum([a * b / e for a, b, e in zip(y, yl, dl)])
        C = row_sum([a * a for a in c]) + row_sum([a * a / e for a, e in zip(yl, dl)]) - rr
        disc = B * B - A * C
        if not (fin(disc) and rr > 0 and disc >= 0):
            return np.inf, -np.inf
        r = math.sqrt(disc)
        a, b = (-B - r) / A, (-B + r) / A
        if not (fin(a) and fin(b)):  # numpy's reductions carry NaN, which these comparisons would not
            raise ValueError("interval end not finite")
        lo, hi = (a if a > lo or l == 0 else lo), (b if b < hi or l == 0 else hi)
    return float(lo), float(hi)


def _interval_ends_array(GB: Array, gc: Array, yB: Array, yc: Array, lam: Array, tau: Array, R: float, s0: float,
                         beta: float) -> tuple[float, float]:
    """:func:`_interval_ends` on arrays, any size."""
    if lam.shape[1]:
        t = np.maximum(np.maximum(tau, lam[:, -1] * (1 + 1e-9) + 1e-300), 0.0)  # an admissible multiplier
        d = t[:, None] - lam
    else:
        t, d = np.zeros(len(GB)), np.ones((len(GB), 0))
    rr = s0 - t * beta - CERT_SOC_MARGIN
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        A = _add(GB * GB, axis=1) + R + _add(yB * yB / d, axis=1)
        B = _add(GB * gc, axis=1) + _add(yB * yc / d, axis=1)
        C = _add(gc * gc, axis=1) + _add(yc * yc / d, axis=1) - rr
        disc = B * B - A * C
        if not (np.isfinite(disc).all() and (rr > 0).all() and (disc >= 0).all()):
            return np.inf, -np.inf
        r = np.sqrt(disc)
        return float(_max((-B - r) / A)), float(np.minimum.reduce((-B + r) / A))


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

    def __init__(self, model: AgentModel, M: Array, R: Array, S: Array, u_max: Array, horizon: int,
                 *, terminal_set: bool = True, terminal_penalty: float = 1e4, backend: str = "fast",
                 cache: ProblemCache | None = None, certify: tuple[AgentModel, ...] = (),
                 cert_form: str = "sdp") -> None:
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
        structure = {"n": n, "m": m, "q": S.shape[0], "H": H, "lasso": bool(S.any()), "terminal_set": terminal_set,
                     "terminal_penalty": terminal_penalty}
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
        self.solver = ParametricSolver(problem_key("qp", {**structure, "settings": settings}, qp_problem),
                                       lambda: qp_problem(**structure), backend, cache, settings)
        self.backend = backend
        # The dense path (agents/denseqp.py): the QP without the terminal cone, by DAQP, where its structure allows
        # (a separable Lasso term; no certified input, or its interval form); Clarabel when the cone does not hold
        weights = separable_weights(S, m)
        self._dense = (DenseLassoQP(H, m, weights, interval=bool(certify) and cert_form == "interval")
                       if backend == "fast" and weights is not None and (not certify or cert_form == "interval")
                       else None)
        # Fixed per agent: the prediction matrices and the stage part of the Hessian.
        self.Phi, self.Gamma, self.Psi = prediction_matrices(model.A, model.B, H)
        self._GH = self.Gamma[(H - 1) * n:]  # x_H = ... + Gamma_H U
        Mh, Rh = sqrtm_psd(M), sqrtm_psd(R)
        Ms = Mh.T @ Mh
        Wm = np.kron(np.eye(H), Ms)
        Wm[(H - 1) * n:, (H - 1) * n:] = 0.0  # x_H is weighted by P, per step
        # Wm: the stage weights on X = [x_1..x_H] (x_0's term is a constant)
        self._H0 = self.Gamma.T @ Wm @ self.Gamma + np.kron(np.eye(H), Rh.T @ Rh)
        self._GtW = self.Gamma.T @ Wm  # f = Gamma' Wm Xf + Gamma_H' P Xf_H
        self._PsiD = self.Psi @ np.kron(np.eye(H), model.D) if p else None  # Psi W = PsiD z (W = D z_n stacked)
        self._pq_key: tuple[bytes, bytes | None] | None = None
        self._pq: tuple = ()

    def _soc_values(self, P: Array, G: Array, x: Array, s0: float, ag: float, beta: float, tau: Array,
                    ball: tuple[Array, float] | None = None) -> dict[str, Array]:
        """The ``soc`` form's data (:func:`qp_problem`) at fixed multipliers ``tau`` (normalised coordinates).

        ``ball = (z_c, rho)``: (*) on ``||z - z_c||^2 <= rho`` instead of ``||z||^2 <= beta``
        (:mod:`~rdlmpc.agents.certify`): the constant parts become ``G (A x + D z_c)`` and
        ``W^.5 (D'P (A x + D z_c) - ag z_c)``, the right-hand side ``s0 + ag ||z_c||^2 - tau rho``."""
        out: dict[str, Array] = {}
        for l, (T, c) in enumerate(self._soc_cones(P, G, x, s0, ag, beta, tau, ball)):
            out[f"cert_T_{l}"], out[f"cert_c_{l}"] = T, c
        return out

    def _soc_cones(self, P: Array, G: Array, x: Array, s0: float, ag: float, beta: float, tau: Array,
                   ball: tuple[Array, float] | None = None) -> list[tuple[Array, Array]]:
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
            T[n:n + m] = self._R_half
            t = 0.0
            if p:
                t = max(float(tau[l]), float(lam[-1]) * (1 + 1e-9) + 1e-300, 0.0)  # an admissible multiplier
                Wh = (V / np.sqrt(t - lam)) @ V.T  # (tau I - H)^-1/2
                if ball is None:
                    T[n + m:], c[n + m:] = Wh @ DPB, Wh @ (DPA @ x)
                else:  # D'P D z_c - ag z_c = V diag(lam) V' z_c (lam: D'PD's eigenvalues shifted by -ag)
                    c[:n] += G @ (self._cert[l][2] @ zc)
                    T[n + m:], c[n + m:] = Wh @ DPB, Wh @ (DPA @ x + (V * lam) @ (V.T @ zc))
            # divided by the right-hand side, so the cone is ||.|| <= 1 whatever the scale; no room left
            # (an empty set) becomes an infeasible cone, and the law is applied
            out.append((T, c, max(np.sqrt(max(0.0, s0 - t * beta - CERT_SOC_MARGIN)), 1e-300)))
        with np.errstate(over="ignore"):  # r = 1e-300 (no room): inf entries, an empty set downstream
            return [(T / r, c / r) for T, c, r in out]

    def _interval(self, P: Array, G: Array, x: Array, s0: float, ag: float, beta: float, tau: Array,
                  ball: tuple[Array, float] | None = None) -> tuple[float, float]:
        """:func:`_interval_of` of :meth:`_soc_cones` (one input), each cone ``||T u + c|| <= r`` as its quadratic
        ``A u^2 + 2 B u + C <= 0`` in closed form, all vertices at once, without forming ``T`` and ``c``: the
        ``W^.5`` rows enter through ``V' D'P B`` and ``V' D'P (A x + ...)`` in the eigenbasis of ``D'PD - ag I``,
        where ``W`` is diagonal. The same set (``tests/test_certify.py`` holds the ends to :meth:`_soc_cones`');
        no room (``r^2 <= 0``) or a non-finite term: empty (``lo > hi``)."""
        GB, GA, GD, lam0, Vt, yB, YA, R = self._interval_fixed(P, G)
        gc, yc = GA @ x, YA @ x  # (L, n), (L, p)
        lam = lam0 - ag
        if ball is not None and self.p:
            zc, beta = np.asarray(ball[0], dtype=float), float(ball[1])
            s0 = s0 + ag * float(zc @ zc)
            gc = gc + GD @ zc
            yc = yc + lam * (Vt @ zc)
        return _interval_ends(GB, gc, yB, yc, lam, np.asarray(tau, dtype=float), R, s0, beta)

    def _interval_fixed(self, P: Array, G: Array) -> tuple:
        """:meth:`_interval`'s terms of ``P`` alone, stacked over the vertices: ``G B`` (L, n), ``G A`` (L, n, n),
        ``G D`` (L, n, p), the eigenvalues ``Lambda_0`` (L, p) and ``V'`` of ``D'PD``, ``V' D'P B`` (L, p),
        ``V' D'P A`` (L, p, n) and ``||R^.5||^2``; kept for the last ``P`` (with ``lmi_reuse``, many steps)."""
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
            self._ivl_key, self._ivl = key, (GB, GA, GD, lam0, Vt, yB, YA, R)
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
            Mf[:, -self.n:] += GH.T @ Pn
            Cf = np.linalg.solve(Lc, Mf)
            L_T = L_T_GH = None
            if self.terminal_set and Q is not None:
                Qi = np.linalg.inv(0.5 * (Q + Q.T))
                L_T = np.linalg.cholesky(0.5 * (Qi + Qi.T)).T
                L_T_GH = L_T @ GH
            self._pq_key, self._pq = key, (np.ascontiguousarray(Lc.T), Cf, L_T, L_T_GH)
        return self._pq

    def solve(self, x0: Array, z: Array, P: Array, Q: Array | None = None,
              cert: tuple[float, float, float, Array] | None = None) -> QPSolution:
        """Solve from ``x0`` with neighbour predictions ``z`` ``(H, p)``, terminal ``P`` and set ``Q``.

        ``cert = (gamma, alpha, beta, tau)`` of the certificate whose (*) ``u_0`` must satisfy (required
        when the QP was built with ``certify``; ``tau`` per vertex, used by the ``soc`` form); ``P`` is its
        ``gamma Q^-1``. A fifth entry ``(z_c, rho)`` (``soc``/interval form only) certifies on the ball
        ``||z - z_c||^2 <= rho`` instead of ``||z||^2 <= beta``.
        """
        s = max(float(np.linalg.norm(x0)), 1e-12)
        H, n = self.H, self.n
        x0n = np.asarray(x0, dtype=float) / s
        Xf = self.Phi @ x0n  # free response, normalised: Phi x0 + Psi W, W the stacked D z_n
        if self._PsiD is not None:
            Xf += self._PsiD @ (np.asarray(z, dtype=float).reshape(H * self.p) / s)
        Xf_H = Xf[(H - 1) * n:]
        if self.terminal_set and Q is None:
            raise ValueError("HorizonQP.solve: this QP has a terminal set, so Q is required")
        LcT, Cf, L_T, L_T_GH = self._terminal(P, Q)
        values = {"cost_factor": LcT, "cost_offset": Cf @ Xf}  # ||Lc' U + Lc^-1 f||^2
        if self.terminal_set:
            values["terminal_set_map"] = s * L_T_GH
            values["terminal_set_offset"] = s * (L_T @ Xf_H)
        return self._solve(values, s, x0n, P, cert,
                           lambda U: np.concatenate((x0n[None, :], (Xf + self.Gamma @ U).reshape(H, n))))

    def solve_quadratic(self, x0: Array, hessian: Array, linear: Array, terminal: tuple[Array, Array] | None,
                        P: Array, Q: Array | None, cert: tuple[float, float, float, Array] | None,
                        states: Callable[[Array], Array]) -> QPSolution:
        """The same constraints (bounds, terminal set, certified ``u_0``) under another quadratic cost.

        The cost is ``U' hessian U + 2 linear' U`` (+ the Lasso term) and the terminal state is
        ``x_H = T_0 + T_1 U`` with ``terminal = (T_0, T_1)``, all in *original* coordinates;
        ``states(U)`` gives the predicted ``x_0..x_H`` ``(H + 1, n)`` of an input plan (original
        coordinates). Used by the cooperative iterations (:mod:`~rdlmpc.agents.cooperation`), whose
        cost is the neighbourhood's. ``P`` is the certificate's ``gamma Q^-1`` (for the certified-input
        constraint only).
        """
        s = max(float(np.linalg.norm(x0)), 1e-12)
        x0n = np.asarray(x0, dtype=float) / s
        Hs = 0.5 * (hessian + hessian.T)
        Lc = np.linalg.cholesky(Hs)  # >= I (x) R > 0
        # on U / s the cost is divided by s^2: the Hessian is unchanged, the linear term divided by s
        values = {"cost_factor": np.ascontiguousarray(Lc.T), "cost_offset": np.linalg.solve(Lc, linear / s)}
        if self.terminal_set:
            if Q is None or terminal is None:
                raise ValueError("HorizonQP.solve_quadratic: this QP has a terminal set, so Q and terminal are "
                                 "required")
            L_T = self._terminal(P, Q)[2]
            values["terminal_set_map"] = s * (L_T @ terminal[1])  # x_H = T_0 + s T_1 (U / s)
            values["terminal_set_offset"] = L_T @ terminal[0]
        H, m = self.H, self.m
        return self._solve(values, s, x0n, P, cert, lambda U: states((U * s).reshape(H, m)) / s)

    def _solve(self, values: dict[str, Array], s: float, x0n: Array, P: Array,
               cert: tuple[float, float, float, Array] | None, states) -> QPSolution:
        """Add the data common to every cost (Lasso weight, bounds, certified ``u_0``) and solve."""
        H, n, m = self.H, self.n, self.m
        values["lasso_weight"] = self._S_value / s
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
        status, U, t = self._dense.solve(values["cost_factor"], values["cost_offset"], s, values["u_max"],
                                         values.get("cert_lo", -np.inf), values.get("cert_hi", np.inf))
        if status == "infeasible":
            return QPSolution(False, status, np.full((H, m), np.nan), np.full((H + 1, n), np.nan), t)
        if U is None:
            return None
        if self.terminal_set:
            r = values["terminal_set_map"] @ U + values["terminal_set_offset"]
            if not float(r @ r) <= 1.0:
                return None
        return QPSolution(True, status, U.reshape(H, m) * s, states(U) * s, t)
