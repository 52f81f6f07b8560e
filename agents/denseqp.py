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
point). The split Hessian ``[H -H; -H H]`` is singular; the term ``mu U+'U-`` makes it positive definite
(:func:`split_hessian`) and leaves the minimiser where it was: it is ``>= 0`` on the bounds and ``0`` at the
complementary split of the relaxation's minimiser, which is then the split problem's unique minimiser. So
DAQP solves it in one dual active-set pass, without proximal iterations (whose answer is only as close to the
minimiser as their stopping test: 2e-7 on this project's QPs). Without a Lasso term the QP is ``U`` alone,
positive definite.

**Why DAQP.** Measured on this project's QPs against Clarabel (which solves the cone program) and the
other dense QP solvers on PyPI (PIQP, ProxSuite, OSQP): ``docs/performance.md``, "The control step".

**Factorised once per certificate, each solve pure.** The Hessian depends on ``L`` alone, which changes with
the certificate only; DAQP's workspace (``daqp.Model``) holds its factorisation, set up when ``L``'s bits
change. Each solve then updates the linear term and the bounds with every constraint marked inactive (a cold
start) and solves: without proximal iterations DAQP keeps nothing else of the last solve, so a solve is a
function of its data alone (``tests/test_denseqp.py`` solves the same QPs in two orders, bit for bit) and a
node reproduces the reference loop bit for bit. The first solve after a set-up goes through the same update,
so it takes the path every later one takes.
"""

from __future__ import annotations

import numpy as np

from ..plant.validate import Array
from . import lapack
from .base import all_finite

#: ``mu`` of the positive-definite split (:func:`split_hessian`) as a fraction of a lower bound on ``lambda_min(H)``:
#: the split's smallest eigenvalue is ``min(mu, 2 lambda_min(H) - mu)``, so at ``mu = lambda_min(H)`` (half the
#: bound of positive definiteness) it is ``lambda_min(H)`` and the split is conditioned like ``H`` within a factor 2.
SPLIT_MU = 1.0
#: DAQP's settings: no proximal iterations (the Hessian is positive definite, so none are needed, and without
#: them a solve keeps nothing of the one before).
DAQP_SETTINGS = {"eps_prox": 0.0}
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


def split_hessian(Hq: Array, mu: float | None = None, out: Array | None = None) -> Array | None:
    """The Hessian of ``0.5 U'Hq U + mu U+'U-`` in ``(U+, U-)``: ``[Hq, mu I - Hq; mu I - Hq, Hq]`` (into ``out``
    when given); ``mu`` None: ``SPLIT_MU lambda_min(Hq)``, and None when ``Hq`` is not positive definite.

    In ``p = U+ - U-``, ``q = U+ + U-`` (``|z|^2 = (|p|^2 + |q|^2) / 2``) the form ``z'Hz`` is
    ``p'(Hq - mu/2 I) p + mu/2 |q|^2``: its smallest eigenvalue is ``min(mu, 2 lambda_min(Hq) - mu)``, positive for
    ``0 < mu < 2 lambda_min(Hq)``."""
    if mu is None:
        lam = float(lapack.eigvalsh(Hq)[0])
        if not lam > 0.0:  # also NaN
            return None
        mu = SPLIT_MU * lam
    n = Hq.shape[0]
    out = np.empty((2 * n, 2 * n)) if out is None else out
    out[:n, :n] = out[n:, n:] = Hq
    off = -Hq
    off.flat[:: n + 1] += mu
    out[:n, n:] = out[n:, :n] = off
    return out


class DenseLassoQP:
    """The relaxation of the module docstring for one horizon ``H`` and input size ``m``.

    ``weights``: :func:`separable_weights` of the Lasso matrix (original units; divided by the scale
    ``s`` at each solve); ``interval``: whether ``u_0`` has the certified interval (``m = 1``); ``floor``: a
    lower bound on ``lambda_min(L'L)`` the caller knows (``HorizonQP``: ``H_k >= I (x) R``), which sets the
    split's ``mu`` without an eigenvalue per certificate; 0: ``lambda_min`` computed per ``L``.
    """

    def __init__(self, H: int, m: int, weights: Array, interval: bool, floor: float = 0.0) -> None:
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
        self._model = None  # daqp.Model: the Hessian of the last L, factorised (None: not set up, or not PD)
        self._mu = SPLIT_MU * 2.0 * floor if floor > 0.0 else None  # Hq = 2 L'L >= 2 floor I
        self._split = np.empty((2 * self.Hm, 2 * self.Hm)) if self.lasso else None
        nv = 2 * self.Hm if self.lasso else self.Hm
        # u_0 = U+_0 - U-_0 as DAQP's one general row (the split); without the split it is a simple bound
        self._A = np.zeros((1, nv)) if self.lasso and interval else np.zeros((0, nv))
        if self._A.shape[0]:
            self._A[0, 0], self._A[0, self.Hm] = 1.0, -1.0

    def _setup(self, L: Array, f: Array, bu: Array, bl: Array):
        """DAQP's workspace for ``L``'s Hessian ``2 L' L`` (split when there is a Lasso term), set up when ``L``'s
        bits change (once per certificate: ``L`` is the Cholesky factor of the condensed Hessian ``H_k``); None
        when it is not positive definite or DAQP refuses it."""
        key = L.tobytes()
        if key != self._key:
            Hq = 2.0 * (L.T @ L)
            Hq = 0.5 * (Hq + Hq.T)
            model = None
            # the caller's floor first; if DAQP finds that split not positive definite (a floor that does not
            # hold), mu from lambda_min(Hq)
            for mu in (self._mu, None) if self._mu is not None else (None,):
                hess = split_hessian(Hq, mu, self._split) if self.lasso else Hq
                if hess is None or not all_finite(hess):
                    break
                model = self._daqp.Model()
                model.settings = DAQP_SETTINGS
                if model.setup(hess, f, self._A, bu, bl)[0] >= 0:
                    break
                model = None
                if not self.lasso:
                    break
            self._key, self._model = key, model
        return self._model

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
        else:
            f, bu, bl = g, ub.copy(), -ub
            if self.interval:
                bu[0], bl[0] = min(bu[0], hi), max(bl[0], lo)
        if not bl[0] <= bu[0] or (self.interval and not lo <= hi):
            return "infeasible", None, 0.0
        model = self._setup(L, f, bu, bl)
        if model is None:
            return "solver_error: DAQP refused the Hessian (not positive definite)", None, 0.0
        # every constraint inactive: a cold start, so the solve is a function of this data alone
        model.update(f=f, bupper=bu, blower=bl, sense=np.zeros(bu.shape[0], dtype=np.intc))
        x, _, flag, info = model.solve()
        t = float(info["solve_time"])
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
