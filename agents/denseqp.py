"""The condensed Lasso QP solved by a dense active-set QP solver (DAQP), its terminal set checked afterwards.

:class:`~rdlmpc.agents.horizon_qp.HorizonQP`'s problem (``backend = "fast"``) in normalised units is::

    min  ||L U + c||^2 + sum_n ||W u_n||_1 + w_T sigma
    s.t. |U| <= u_max,  lo <= u_0 <= hi (certified input, interval form),  ||G U + d|| <= 1 + sigma

with ``W`` diagonal (the Lasso weight ``S / s``). It is a second-order-cone program because of the
terminal set alone. Dropping the cone (and ``sigma``) gives a relaxation; when the relaxation's
minimiser satisfies ``||G U + d|| <= 1`` it is feasible for the full problem with ``sigma = 0`` at the
same objective, so it is the full problem's minimiser (unique: the cost is strictly convex in ``U``).
:meth:`DenseLassoQP.solve` solves the relaxation; the caller checks the cone and solves the full problem
with Clarabel when it does not hold (or when the dense solve fails). On the paper's chain the terminal
set is never active (``docs/performance.md``, "The control step").

The relaxation is a QP after the sign split ``U = U+ - U-``, ``U+, U- >= 0``: the l1 term becomes
linear, ``w'(U+ + U-)``, and ``0 <= U+, U- <= u_max`` are simple bounds whose set of ``U`` is the box
``|U| <= u_max`` (``U <= U+ <= u_max``, ``U >= -U- >= -u_max``, and ``U+ = max(U, 0)`` reaches every
point). The split Hessian ``[H -H; -H H]`` is singular, which DAQP solves by proximal-point iterations
(:data:`EPS_PROX`). Without a Lasso term the QP is ``U`` alone, positive definite, no proximal term.

**Why DAQP.** Measured on this project's QPs against Clarabel (which solves the cone program) and the
other dense QP solvers on PyPI (PIQP, ProxSuite, OSQP): ``docs/performance.md``, "The control step".

**Pure.** Every solve starts cold (no working set kept from the last solve), so a solve is a function of
its data alone: a node reproduces the reference loop bit for bit and a repeated solve gives the same bits.
What depends on the certificate alone (the split Hessian, from ``L``) is built once per ``L``.
"""

from __future__ import annotations

import numpy as np

from ..plant.validate import Array
from .base import all_finite

#: DAQP's proximal weight for the split (singular) Hessian: DAQP's own suggestion for MPC-sized problems;
#: the proximal iterations converge to the exact minimiser whatever its value, so it sets their number only.
EPS_PROX = 1e-6
#: DAQP's exit flags: 1 optimal; -1 infeasible (the rest: cycling, unbounded, iteration limit, ...).
DAQP_OPTIMAL, DAQP_INFEASIBLE = 1, -1


def separable_weights(S: Array, m: int) -> Array | None:
    """The per-input weights ``w`` with ``||S u||_1 = sum_i w_i |u_i|`` (S square diagonal, or zero), else None."""
    S = np.atleast_2d(np.asarray(S, dtype=float))
    if not S.any():
        return np.zeros(m)
    if S.shape != (m, m) or np.any(S - np.diag(np.diag(S))):
        return None
    return np.abs(np.diag(S))


class DenseLassoQP:
    """The relaxation of the module docstring for one horizon ``H`` and input size ``m``.

    ``weights``: :func:`separable_weights` of the Lasso matrix (original units; divided by the scale
    ``s`` at each solve); ``interval``: whether ``u_0`` has the certified interval (``m = 1``).
    """

    def __init__(self, H: int, m: int, weights: Array, interval: bool) -> None:
        import daqp  # the maths' only use of it: imported where it is needed

        self._daqp = daqp
        self.H, self.m = H, m
        self.Hm = H * m
        self._rep = np.tile(np.arange(m), H)  # U's entries' input index: u_max[_rep] is U's bound
        self.w = np.asarray(weights, dtype=float)[self._rep]
        self.lasso = bool(self.w.any())
        self.interval = interval
        if interval and m != 1:
            raise ValueError("DenseLassoQP: the certified interval is for one input (m = 1)")
        self._key: bytes | None = None
        self._hess: Array = np.zeros((0, 0))
        nv = 2 * self.Hm if self.lasso else self.Hm
        # u_0 = U+_0 - U-_0 as DAQP's one general row (the split); without the split it is a simple bound
        self._A = np.zeros((1, nv)) if self.lasso and interval else np.zeros((0, nv))
        if self._A.shape[0]:
            self._A[0, 0], self._A[0, self.Hm] = 1.0, -1.0

    def _hessian(self, L: Array) -> Array:
        """``2 L' L`` (``||L U + c||^2``'s), split when there is a Lasso term; kept for the last ``L`` (one per
        certificate: ``L`` is the Cholesky factor of the condensed Hessian ``H_k``)."""
        key = L.tobytes()
        if key != self._key:
            Hq = 2.0 * (L.T @ L)
            Hq = 0.5 * (Hq + Hq.T)
            self._key, self._hess = key, (np.block([[Hq, -Hq], [-Hq, Hq]]) if self.lasso else Hq)
        return self._hess

    def solve(
        self, L: Array, c: Array, s: float, u_max: Array, lo: float = -np.inf, hi: float = np.inf
    ) -> tuple[str, Array | None, float]:
        """``(status, U, solve time)`` of the relaxation: status ``optimal`` (``U`` its minimiser, ``(H m,)``),
        ``infeasible`` (the interval and the bounds do not meet) or ``solver_error: ...`` (``U`` None).

        ``L``, ``c``: the cost ``||L U + c||^2``; ``s``: the scale (the Lasso weight is ``w / s``);
        ``u_max``: the bound ``(m,)`` in normalised units; ``lo``, ``hi``: ``u_0``'s certified interval."""
        Hm = self.Hm
        g = 2.0 * (L.T @ c)
        ub = np.asarray(u_max, dtype=float)[self._rep]
        if self.lasso:
            w = self.w / s
            nb = 2 * Hm + self._A.shape[0]
            f, bu, bl = np.empty(2 * Hm), np.empty(nb), np.zeros(nb)
            f[:Hm], f[Hm:] = g + w, w - g
            bu[:Hm] = bu[Hm : 2 * Hm] = ub
            if self.interval:
                bu[-1], bl[-1] = hi, lo
            eps = EPS_PROX
        else:
            f, bu, bl = g, ub.copy(), -ub
            if self.interval:
                bu[0], bl[0] = min(bu[0], hi), max(bl[0], lo)
            eps = 0.0
        if not bl[0] <= bu[0] or (self.interval and not lo <= hi):
            return "infeasible", None, 0.0
        x, _, flag, info = self._daqp.solve(self._hessian(L), f, self._A, bu, bl, eps_prox=eps)
        t = float(info["solve_time"]) + float(info["setup_time"])
        if flag == DAQP_INFEASIBLE:
            return "infeasible", None, t
        x = np.asarray(x, dtype=float)
        if flag != DAQP_OPTIMAL or not all_finite(x):
            return f"solver_error: DAQP exit flag {flag}", None, t
        # DAQP computes the primal from its dual: a bound it holds active is met up to rounding; the projection
        # onto the bounds puts it on them, so the caller's checks see them exact
        if self.lasso:
            U = np.minimum(np.maximum(x[:Hm] - x[Hm:], -ub), ub)
            if self.interval:
                U[0] = min(max(U[0], lo), hi)
        else:
            U = np.minimum(np.maximum(x, bl), bu)
        return "optimal", U, t
