"""The finite-horizon l1-regularised QP of Lasso-MPC (eq. 11-12), shared by RD-LMPC and D-MPC.

On the agent's nominal model with the neighbours' predicted states ``z_n`` as known inputs::

    min   sum_{n<H} ( x_n' M x_n + u_n' R u_n + ||S u_n||_1 ) + x_H' P x_H + w_T sigma
    s.t.  x_{n+1} = A x_n + B u_n + D z_n,   x_0 = x(k|k),   |u_n| <= u_max,
          || L_T x_H || <= 1 + sigma,  sigma >= 0                     (terminal set x' Q^-1 x <= 1)

``P`` and ``Q`` come from the agent's LMI each step (RD-LMPC) or are fixed (D-MPC, no
terminal set). The terminal set is softened with an exact-penalty slack so the QP is always
feasible; the LMI law remains the certified fallback.

**Scaling.** Like the LMI, the problem is solved on ``x / s`` (``s = ||x(k|k)||``); the
quadratic terms are homogeneous, the l1 term is not, so it enters as ``||(S / s) u||_1``: an
exact rescaling (the objective is divided by ``s^2``). Every datum is a cvxpy Parameter (the
model too, and the neighbours' effect enters as ``w_n = D z_n / s``, computed in numpy, since
``D z`` would be a product of two parameters), so one DPP problem (:func:`qp_problem`) serves
every agent of the same shape. It is re-solved with Clarabel: from its compiled form
(``backend="fast"``, :mod:`~rdlmpc.agents.compiled`) or through ``problem.solve``
(``backend="cvxpy"``).
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import TYPE_CHECKING

import numpy as np

from ..plant.model import AgentModel, Array
from .compiled import ParametricSolver, ProblemCache, problem_key
from .lmi import BACKENDS, sqrtm_psd

if TYPE_CHECKING:
    import cvxpy as cp


@dataclass(frozen=True)
class QPSolution:
    """``u`` ``(H, m)`` and predicted ``x`` ``(H + 1, n)`` in original coordinates."""

    ok: bool
    status: str
    u: Array
    x: Array
    solve_time: float


def qp_problem(n: int, m: int, q: int, H: int, lasso: bool, terminal_set: bool, terminal_penalty: float
               ) -> cp.Problem:
    """The Lasso QP (module docstring) as one DPP cvxpy problem, every datum a named Parameter.

    Parameters: ``x0`` (n), ``w`` (H, n) (the neighbours' term ``D z_n``), ``A`` (n, n), ``B``
    (n, m), ``M_half`` (n, n), ``R_half`` (m, m), ``lasso_weight`` (q, m), ``u_max`` (m),
    ``terminal_cost_factor`` and ``terminal_set_factor`` (n, n). Variables: ``u`` (H, m),
    ``x`` (H + 1, n) and, with the terminal set, ``terminal_slack``.
    """
    import cvxpy as cp

    x0 = cp.Parameter(n, name="x0")
    w = cp.Parameter((H, n), name="w")
    A = cp.Parameter((n, n), name="A")
    B = cp.Parameter((n, m), name="B")
    Mh = cp.Parameter((n, n), name="M_half")
    Rh = cp.Parameter((m, m), name="R_half")
    L_P = cp.Parameter((n, n), name="terminal_cost_factor")
    L_T = cp.Parameter((n, n), name="terminal_set_factor")
    S = cp.Parameter((q, m), name="lasso_weight")
    umax = cp.Parameter(m, nonneg=True, name="u_max")
    u = cp.Variable((H, m), name="u")
    xs = cp.Variable((H + 1, n), name="x")
    cons = [xs[0] == x0]
    cost = 0
    for k in range(H):
        cons += [xs[k + 1] == A @ xs[k] + B @ u[k] + w[k], cp.abs(u[k]) <= umax]
        cost += cp.sum_squares(Mh @ xs[k]) + cp.sum_squares(Rh @ u[k])
        if lasso:
            cost += cp.norm1(S @ u[k])
    cost += cp.sum_squares(L_P @ xs[H])
    if terminal_set:
        slack = cp.Variable(nonneg=True, name="terminal_slack")
        cons.append(cp.norm(L_T @ xs[H], 2) <= 1 + slack)
        cost += terminal_penalty * slack
    problem = cp.Problem(cp.Minimize(cost), cons)
    if not problem.is_dpp():
        raise AssertionError("HorizonQP: the problem is not DPP")
    return problem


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
        ``fast`` (the compiled problem, Clarabel called directly) or ``cvxpy``
        (``problem.solve``); same formulation, same solver and settings.
    cache : ProblemCache, optional
        Where the compiled problem is found or put (shared by agents of the same shape).
    """

    def __init__(self, model: AgentModel, M: Array, R: Array, S: Array, u_max: Array, horizon: int,
                 *, terminal_set: bool = True, terminal_penalty: float = 1e4, backend: str = "fast",
                 cache: ProblemCache | None = None) -> None:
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
        self.solver = ParametricSolver(problem_key("qp", structure, qp_problem), lambda: qp_problem(**structure),
                                       backend, cache)
        self.backend = backend
        self._fixed = {"A": model.A, "B": model.B, "M_half": sqrtm_psd(M), "R_half": sqrtm_psd(R)}

    def solve(self, x0: Array, z: Array, P: Array, Q: Array | None = None) -> QPSolution:
        """Solve from ``x0`` with neighbour predictions ``z`` ``(H, p)``, terminal ``P`` and set ``Q``."""
        s = max(float(np.linalg.norm(x0)), 1e-12)
        if self.p:
            w = (np.asarray(z, dtype=float).reshape(self.H, self.p) / s) @ self.model.D.T
        else:
            w = np.zeros((self.H, self.n))
        if self.terminal_set:
            if Q is None:
                raise ValueError("HorizonQP.solve: this QP has a terminal set, so Q is required")
            Qi = np.linalg.inv(0.5 * (Q + Q.T))
            L_T = s * np.linalg.cholesky(0.5 * (Qi + Qi.T)).T
        else:
            L_T = np.zeros((self.n, self.n))
        res = self.solver.solve({
            **self._fixed, "x0": np.asarray(x0, dtype=float) / s, "w": w,
            # x' P x = ||L' x||^2 with P = L L'; scale-free.
            "terminal_cost_factor": np.linalg.cholesky(0.5 * (P + P.T)).T, "terminal_set_factor": L_T,
            "lasso_weight": self._S_value / s, "u_max": self.u_max / s})
        status, t, val = res.status, res.solve_time, res.values
        if res.failed or val is None or status not in ("optimal", "optimal_inaccurate"):
            return QPSolution(False, status, np.full((self.H, self.m), np.nan), np.full((self.H + 1, self.n), np.nan), t)
        return QPSolution(status == "optimal", status, val["u"] * s, val["x"] * s, t)
