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
exact rescaling (the objective is divided by ``s^2``). Everything that changes between steps
is a cvxpy Parameter; the problem is built once (DPP) and re-solved with Clarabel (directly,
``backend="fast"``, or through ``problem.solve``, ``backend="cvxpy"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from ..plant.model import AgentModel, Array
from .fastsolve import FastProblem, solve_with
from .lmi import BACKENDS, sqrtm_psd


@dataclass(frozen=True)
class QPSolution:
    """``u`` ``(H, m)`` and predicted ``x`` ``(H + 1, n)`` in original coordinates."""

    ok: bool
    status: str
    u: Array
    x: Array
    solve_time: float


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
        ``fast`` (Clarabel called directly, :class:`~rdlmpc.agents.fastsolve.FastProblem`) or
        ``cvxpy`` (``problem.solve``); same formulation, same solver and settings.
    """

    def __init__(self, model: AgentModel, M: Array, R: Array, S: Array, u_max: Array, horizon: int,
                 *, terminal_set: bool = True, terminal_penalty: float = 1e4, backend: str = "fast") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"HorizonQP.backend: expected one of {list(BACKENDS)}, got {backend!r}")
        if horizon < 1:
            raise ValueError(f"HorizonQP.horizon: must be >= 1, got {horizon}")
        n, m = model.B.shape
        p = model.D.shape[1]
        H = horizon
        self.n, self.m, self.p, self.H = n, m, p, H
        self.u_max = np.asarray(u_max, dtype=float)
        self.terminal_set = terminal_set
        S = np.atleast_2d(np.asarray(S, dtype=float))

        self.x0 = cp.Parameter(n, name="x0")
        self.z = cp.Parameter((H, p), name="z") if p else None
        self.L_P = cp.Parameter((n, n), name="terminal_cost_factor")
        self.L_T = cp.Parameter((n, n), name="terminal_set_factor")
        self.S = cp.Parameter(S.shape, name="lasso_weight")
        self.umax = cp.Parameter(m, nonneg=True, name="u_max")
        self._S_value = S

        self.u = cp.Variable((H, m), name="u")
        self.xs = cp.Variable((H + 1, n), name="x")
        cons = [self.xs[0] == self.x0]
        cost = 0
        Mh, Rh = sqrtm_psd(M), sqrtm_psd(R)
        for k in range(H):
            nxt = model.A @ self.xs[k] + model.B @ self.u[k]
            if p:
                nxt = nxt + model.D @ self.z[k]
            cons += [self.xs[k + 1] == nxt, cp.abs(self.u[k]) <= self.umax]
            cost += cp.sum_squares(Mh @ self.xs[k]) + cp.sum_squares(Rh @ self.u[k])
            if S.any():
                cost += cp.norm1(self.S @ self.u[k])
        cost += cp.sum_squares(self.L_P @ self.xs[H])
        if terminal_set:
            self.slack = cp.Variable(nonneg=True, name="terminal_slack")
            cons.append(cp.norm(self.L_T @ self.xs[H], 2) <= 1 + self.slack)
            cost += terminal_penalty * self.slack
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        if not self.problem.is_dpp():
            raise AssertionError("HorizonQP: the problem is not DPP")
        self.backend = backend
        self._fast = FastProblem(self.problem) if backend == "fast" else None

    def solve(self, x0: Array, z: Array, P: Array, Q: Array | None = None) -> QPSolution:
        """Solve from ``x0`` with neighbour predictions ``z`` ``(H, p)``, terminal ``P`` and set ``Q``."""
        s = max(float(np.linalg.norm(x0)), 1e-12)
        self.x0.value = np.asarray(x0, dtype=float) / s
        if self.z is not None:
            self.z.value = np.asarray(z, dtype=float).reshape(self.H, self.p) / s
        # x' P x = ||L' x||^2 with P = L L'; scale-free.
        self.L_P.value = np.linalg.cholesky(0.5 * (P + P.T)).T
        if self.terminal_set:
            if Q is None:
                raise ValueError("HorizonQP.solve: this QP has a terminal set, so Q is required")
            Qi = np.linalg.inv(0.5 * (Q + Q.T))
            self.L_T.value = s * np.linalg.cholesky(0.5 * (Qi + Qi.T)).T
        else:
            self.L_T.value = np.zeros((self.n, self.n))
        self.S.value = self._S_value / s
        self.umax.value = self.u_max / s
        status, failed, t = solve_with(self.problem, self._fast)
        if failed or self.u.value is None or status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return QPSolution(False, status, np.full((self.H, self.m), np.nan), np.full((self.H + 1, self.n), np.nan), t)
        return QPSolution(status == cp.OPTIMAL, status, self.u.value * s, self.xs.value * s, t)
