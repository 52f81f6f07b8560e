"""C-MPC: Kothare-Balakrishnan-Morari (1996) robust LMI MPC on the whole chain.

One controller, all ``2N`` states, all ``2^N`` vertices ``(Phi_l, Gamma_l)`` of the exact
chain ZOH, and a centralized Kalman predictor on every measurement. Each step::

    min gamma  s.t.  [[1, x'], [x, Q]] >= 0,
                     [[Q, (Phi_l Q + Gamma_l Y)', (M^.5 Q)', (R^.5 Y)'],
                      [Phi_l Q + Gamma_l Y, Q, 0, 0], [M^.5 Q, 0, gamma I, 0], [R^.5 Y, 0, 0, gamma I]] >= 0  (all l)
                     [[X, D Y], [Y' D, Q]] >= 0,  X_hh <= 1,  D = diag(1/u_max)   (input bound)

and ``u = Y Q^-1 x``. Solved on ``x / ||x||`` like the agents' LMI (exact rescaling). The
number of vertex blocks, ``2^N``, is why this does not scale (math notes, section 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..plant.model import Array, ConfigError, DiscreteChain
from .base import STATUS_FALLBACK, STATUS_NONE, STATUS_OPTIMAL, Certificate, ControlDecision, saturate
from .compiled import SOLVER_SETTINGS
from .lmi import certified, sqrtm_psd

if TYPE_CHECKING:
    import cvxpy as cp


@dataclass(frozen=True)
class CMPCParams:
    """Tuning of C-MPC: the weights of eq. 14 (``M I``, ``R I``) and the certificate tolerance."""

    M: float = 1.0
    R: float = 1.0
    margin: float = 1e-7
    cert_tol: float = 1e-7
    backend: str = "cvxpy"

    def __post_init__(self) -> None:
        if not self.M > 0 or not self.R > 0:
            raise ConfigError(f"c_mpc.M/R: weights must be > 0, got M={self.M}, R={self.R}")
        if self.backend not in ("fast", "cvxpy"):
            raise ConfigError(f"c_mpc.backend: expected one of ['fast', 'cvxpy'], got {self.backend!r}")


def kbm_blocks(vertices: list[tuple[Array, Array]], M_half: Array, R_half: Array, Q: Array, Y: Array, X: Array,
               gamma: float, x: Array, u_inv: Array) -> list[Array]:
    """The numeric KBM blocks, in the order of :attr:`CentralizedMPC.names`, symmetrised.

    The input LMI is written after the congruence ``diag(1/u_max, I)``: ``[[X, D Y], [Y' D, Q]] >= 0``
    with ``D = diag(u_inv)`` and ``X_hh <= 1``, returned as the diagonal block ``diag(1 - X_hh)``.
    """
    n, m = Q.shape[0], Y.shape[0]
    Z = np.zeros
    out = [np.block([[np.ones((1, 1)), x[None, :]], [x[:, None], Q]])]
    for Phi, Gam in vertices:
        V = Phi @ Q + Gam @ Y
        out.append(np.block([
            [Q, V.T, (M_half @ Q).T, (R_half @ Y).T],
            [V, Q, Z((n, n)), Z((n, m))],
            [M_half @ Q, Z((n, n)), gamma * np.eye(n), Z((n, m))],
            [R_half @ Y, Z((m, n)), Z((m, n)), gamma * np.eye(m)],
        ]))
    DY = np.diag(u_inv) @ Y
    out.append(np.block([[X, DY], [DY.T, Q]]))
    out.append(np.diag(1.0 - np.diag(X)))
    return [0.5 * (b + b.T) for b in out]


class CentralizedMPC:
    """KBM robust MPC for the whole chain (implements :class:`~rdlmpc.agents.base.CentralController`)."""

    def __init__(self, chain: DiscreteChain, params: CMPCParams = CMPCParams()) -> None:
        # Imported here, not at module level: the configuration imports CMPCParams, and an agent
        # process, which never builds this, should not pay cvxpy's import.
        import cvxpy as cp

        from .fastsolve import FastProblem

        spec = chain.spec
        self.params = params
        self.vertices = chain.chain_vertices()
        n, m = spec.n_states, spec.n_links
        self.n, self.m = n, m
        self.u_max = np.array(spec.u_max, dtype=float)
        self.M_half = sqrtm_psd(params.M * np.eye(n))
        self.R_half = sqrtm_psd(params.R * np.eye(m))
        self.x = cp.Parameter(n, name="x_normalised")
        # Input LMI after the congruence diag(1/u_max, I): data of order one at any ||x||.
        self.u_inv = cp.Parameter(m, nonneg=True, name="inverse_input_bound")
        self.gamma = cp.Variable(name="gamma")
        self.Q = cp.Variable((n, n), symmetric=True, name="Q")
        self.Y = cp.Variable((m, n), name="Y")
        self.X = cp.Variable((m, m), symmetric=True, name="X")
        Q, Y, X, g = self.Q, self.Y, self.X, self.gamma
        Mh, Rh = self.M_half, self.R_half
        xcol = cp.reshape(self.x, (n, 1), order="F")
        eps = params.margin
        cons = [_psd(cp.bmat([[np.ones((1, 1)), xcol.T], [xcol, Q]]), eps)]
        for Phi, Gam in self.vertices:
            V = Phi @ Q + Gam @ Y
            cons.append(_psd(cp.bmat([
                [Q, V.T, (Mh @ Q).T, (Rh @ Y).T],
                [V, Q, np.zeros((n, n)), np.zeros((n, m))],
                [Mh @ Q, np.zeros((n, n)), g * np.eye(n), np.zeros((n, m))],
                [Rh @ Y, np.zeros((m, n)), np.zeros((m, n)), g * np.eye(m)],
            ]), eps))
        DY = cp.diag(self.u_inv) @ Y
        cons.append(_psd(cp.bmat([[X, DY], [DY.T, Q]]), eps))
        cons.append(cp.diag(X) <= 1 - eps)
        self.names = ("x_in_ellipsoid",) + tuple(f"decrease_vertex_{l}" for l in range(len(self.vertices))) + (
            "input_bound", "input_diag")
        self.problem = cp.Problem(cp.Minimize(g), cons)
        if not self.problem.is_dpp():
            raise AssertionError("CentralizedMPC: the problem is not DPP")
        self.last: tuple[float, Array, Array] | None = None  # (gamma, Q, F) last certified
        self._fast = FastProblem(self.problem, dict(SOLVER_SETTINGS)) if params.backend == "fast" else None

    def warm_up(self, x_hat: Array) -> None:
        """Compile the problem with one solve, then forget the result."""
        last = self.last
        self.step(0, x_hat)
        self.last = last

    def step(self, k: int, x_hat: Array) -> ControlDecision:
        x_hat = np.asarray(x_hat, dtype=float)
        s = max(float(np.linalg.norm(x_hat)), 1e-12)
        self.x.value = x_hat / s
        self.u_inv.value = s / self.u_max
        from .fastsolve import solve_with

        status, failed, t = solve_with(self.problem, self._fast, dict(SOLVER_SETTINGS))
        eig: tuple[float, ...] = tuple(np.nan for _ in self.names)
        ok = False
        if not failed and self.Q.value is not None and self.gamma.value is not None:
            Qn, Yn, Xn, gn = self.Q.value, self.Y.value, self.X.value, float(self.gamma.value)
            blocks = kbm_blocks(self.vertices, self.M_half, self.R_half, Qn, Yn, Xn, gn, self.x.value, self.u_inv.value)
            eig = tuple(float(np.linalg.eigvalsh(b).min()) for b in blocks)
            ok = status == "optimal" and certified(blocks, eig, self.params.cert_tol)
        detail = ""
        if ok:
            Q = 0.5 * (Qn + Qn.T) * s**2
            self.last = (gn * s**2, Q, np.linalg.solve(Qn.T, Yn.T).T)
            cstatus, fallback = STATUS_OPTIMAL, False
        else:
            detail = f"KBM LMI not certified: solver {status}"
            cstatus, fallback = (STATUS_FALLBACK if self.last else STATUS_NONE), True
        if self.last is None:
            u = saturate(np.zeros(self.m), self.u_max)
            gamma, Q, F = np.nan, np.full((self.n, self.n), np.nan), np.full((self.m, self.n), np.nan)
        else:
            gamma, Q, F = self.last
            u = saturate(F @ x_hat, self.u_max)
        cert = Certificate(gamma=gamma, Q=Q, F=F, K=np.zeros((self.m, 0)), alpha=0.0, beta=0.0, status=cstatus,
                           fallback=fallback, solver_status=status, lmi_min_eig=eig, lmi_names=self.names,
                           solve_time=t, detail=detail)
        return ControlDecision(u=u, certificate=cert)


def _psd(expr: cp.Expression, eps: float) -> cp.Constraint:
    return 0.5 * (expr + expr.T) >> eps * np.eye(expr.shape[0])
