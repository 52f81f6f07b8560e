"""C-MPC: Kothare-Balakrishnan-Morari (1996) robust LMI MPC on the whole system.

One controller, every state, every vertex ``(Phi_l, Gamma_l)`` of the whole system's polytope
(the product of the agents' vertex sets: ``prod_i L_i``, ``2^N`` for the paper's chain; each
the exact ZOH of the whole continuous system in continuous time), and a centralized Kalman
predictor on every measurement. With one agent this is KBM's robust MPC itself. Each step::

    min gamma  s.t.  [[1, x'], [x, Q]] >= 0,
                     [[Q, (Phi_l Q + Gamma_l Y)', (M^.5 Q)', (R^.5 Y)'],
                      [Phi_l Q + Gamma_l Y, Q, 0, 0], [M^.5 Q, 0, gamma I, 0], [R^.5 Y, 0, 0, gamma I]] >= 0  (all l)
                     [[X, D Y], [Y' D, Q]] >= 0,  X_hh <= 1,  D = diag(1/u_max)   (input bound)

and ``u = Y Q^-1 x``, with ``M = blockdiag(M_i)`` and ``R = blockdiag(R_i)`` (the system's
weights). Solved on ``x / ||x||`` like the agents' LMI (exact rescaling). The number of vertex
blocks is why this does not scale (math notes, section 1): past ``max_vertices`` it refuses,
with the count and an estimate of the time per step (:func:`~rdlmpc.agents.cmpc_params.estimated_step_time`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..plant.discrete import DiscreteSystem
from ..plant.validate import Array
from .base import (
    STATUS_FALLBACK,
    STATUS_NONE,
    STATUS_OPTIMAL,
    STATUS_REUSED,
    ControlDecision,
    LMICertificate,
    saturate,
)
from .cmpc_params import CMPCParams, check_size
from .compiled import SOLVER_SETTINGS
from .lapack import sqrtm_psd
from .lmi import certified

if TYPE_CHECKING:
    import cvxpy as cp


def kbm_blocks(
    vertices: list[tuple[Array, Array]],
    M_half: Array,
    R_half: Array,
    Q: Array,
    Y: Array,
    X: Array,
    gamma: float,
    x: Array,
    u_inv: Array,
) -> list[Array]:
    """The numeric KBM blocks, in the order of :attr:`CentralizedMPC.names`, symmetrised.

    The input LMI is written after the congruence ``diag(1/u_max, I)``: ``[[X, D Y], [Y' D, Q]] >= 0``
    with ``D = diag(u_inv)`` and ``X_hh <= 1``, returned as the diagonal block ``diag(1 - X_hh)``.
    """
    n, m = Q.shape[0], Y.shape[0]
    Z = np.zeros
    out = [np.block([[np.ones((1, 1)), x[None, :]], [x[:, None], Q]])]
    for Phi, Gam in vertices:
        V = Phi @ Q + Gam @ Y
        out.append(
            np.block(
                [
                    [Q, V.T, (M_half @ Q).T, (R_half @ Y).T],
                    [V, Q, Z((n, n)), Z((n, m))],
                    [M_half @ Q, Z((n, n)), gamma * np.eye(n), Z((n, m))],
                    [R_half @ Y, Z((m, n)), Z((m, n)), gamma * np.eye(m)],
                ]
            )
        )
    DY = np.diag(u_inv) @ Y
    out.append(np.block([[X, DY], [DY.T, Q]]))
    out.append(np.diag(1.0 - np.diag(X)))
    return [0.5 * (b + b.T) for b in out]


class CentralizedMPC:
    """KBM robust MPC for the whole system: ``step(k, x_hat)``, every input from the whole estimate."""

    def __init__(self, discrete: DiscreteSystem, params: CMPCParams = CMPCParams()) -> None:
        # Imported here, not at module level: an agent process imports this module (the factory,
        # agents/build.py, builds every method) but never builds this, and should not pay cvxpy's import.
        import cvxpy as cp

        from .fastsolve import FastProblem

        check_size(discrete, params)
        system = discrete.system
        self.params = params
        self.vertices = discrete.whole_vertices()
        n, m = system.n_states, system.n_inputs
        self.n, self.m = n, m
        self.u_max = system.u_max_vector()
        M, R = system.weights()
        self.M_half = sqrtm_psd(M)
        self.R_half = sqrtm_psd(R)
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
            cons.append(
                _psd(
                    cp.bmat(
                        [
                            [Q, V.T, (Mh @ Q).T, (Rh @ Y).T],
                            [V, Q, np.zeros((n, n)), np.zeros((n, m))],
                            [Mh @ Q, np.zeros((n, n)), g * np.eye(n), np.zeros((n, m))],
                            [Rh @ Y, np.zeros((m, n)), np.zeros((m, n)), g * np.eye(m)],
                        ]
                    ),
                    eps,
                )
            )
        DY = cp.diag(self.u_inv) @ Y
        cons.append(_psd(cp.bmat([[X, DY], [DY.T, Q]]), eps))
        cons.append(cp.diag(X) <= 1 - eps)
        self.names = (
            ("x_in_ellipsoid",)
            + tuple(f"decrease_vertex_{l}" for l in range(len(self.vertices)))
            + ("input_bound", "input_diag")
        )
        self.problem = cp.Problem(cp.Minimize(g), cons)
        if not self.problem.is_dpp():
            raise AssertionError("CentralizedMPC: the problem is not DPP")
        self.last: tuple[float, Array, Array] | None = None  # (gamma, Q, F) last certified
        # the last certified solution in original coordinates (Q, Y, X, gamma), for its re-check at a later state
        self._last_solution: tuple[Array, Array, Array, float] | None = None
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
            eig, ok = self._check(Qn, Yn, Xn, gn)
            # certified by the eigenvalues at the returned values, as the agents' LMI: an inaccurate solve
            # whose blocks check out is a certificate (its gamma only maybe not the smallest)
            ok = ok and status in ("optimal", "optimal_inaccurate")
        detail = ""
        if ok:
            Q = 0.5 * (Qn + Qn.T) * s**2
            self.last = (gn * s**2, Q, np.linalg.solve(Qn.T, Yn.T).T)
            self._last_solution = (Qn * s**2, Yn * s**2, Xn, gn * s**2)
            cstatus, fallback = STATUS_OPTIMAL, False
        elif self._last_solution is not None and (again := self._recheck_last(s))[1]:
            # KBM's invariance: the last solution's decrease and input blocks do not depend on the state, so
            # it stays a certificate while the state lies in its ellipsoid (re-checked here by eigenvalues)
            eig = again[0]
            detail = f"KBM LMI not solved (solver {status}); the last certificate re-checked at this state"
            cstatus, fallback = STATUS_REUSED, False
        else:
            detail = f"KBM LMI not certified: solver {status}"
            cstatus, fallback = (STATUS_FALLBACK if self.last else STATUS_NONE), True
        if self.last is None:
            u = saturate(np.zeros(self.m), self.u_max)
            gamma, Q, F = np.nan, np.full((self.n, self.n), np.nan), np.full((self.m, self.n), np.nan)
        else:
            gamma, Q, F = self.last
            u = saturate(F @ x_hat, self.u_max)
        cert = LMICertificate(
            gamma=gamma,
            Q=Q,
            F=F,
            K=np.zeros((self.m, 0)),
            alpha=0.0,
            beta=0.0,
            status=cstatus,
            fallback=fallback,
            solver_status=status,
            lmi_min_eig=eig,
            lmi_names=self.names,
            solve_time=t,
            detail=detail,
            x_hat=np.asarray(x_hat, dtype=float),
        )
        return ControlDecision(u=u, certificate=cert)

    def _check(self, Qn: Array, Yn: Array, Xn: Array, gn: float) -> tuple[tuple[float, ...], bool]:
        """Each block's smallest eigenvalue at normalised values, and whether every block is certified."""
        blocks = kbm_blocks(self.vertices, self.M_half, self.R_half, Qn, Yn, Xn, gn, self.x.value, self.u_inv.value)
        eig = tuple(float(np.linalg.eigvalsh(b).min()) for b in blocks)
        return eig, certified(blocks, eig, self.params.cert_tol)

    def _recheck_last(self, s: float) -> tuple[tuple[float, ...], bool]:
        """The last certified solution's blocks at this step's data, normalised by this step's ``s`` (every block
        is homogeneous of degree one in ``(Q, Y, gamma)``, and ``X`` is scale-free: the exact rescaling of the
        solve)."""
        Q, Y, X, gamma = self._last_solution
        return self._check(Q / s**2, Y / s**2, X, gamma / s**2)


def _psd(expr: cp.Expression, eps: float) -> cp.Constraint:
    return 0.5 * (expr + expr.T) >> eps * np.eye(expr.shape[0])
