"""Inequality (*) of the math notes (section 2) at a *given* input, for every ``z`` in the ball ``||z||^2 <= beta``.

The LMI of eq. 20 certifies the law ``u = F x + K z``. An applied input ``u`` that is fixed before the
neighbours' true state ``z`` is known (the QP's first input, or the law at the estimate) is certified
by (*) at ``u`` for every vertex ``l`` and every ``z`` with ``||z||^2 <= beta``::

    g_l(z) = V(A_l x + B_l u + D_l z) - V(x) + x'Mx + u'Ru - alpha (gamma ||z||^2 - beta V(x)) <= 0

``g_l`` is a quadratic in ``z``: ``g_l(z) = z' H z + 2 b' z + g0`` with ``H = D'PD - alpha gamma I``,
``b = D'P c``, ``c = A x + B u``, ``g0 = c'Pc - (1 - alpha beta) x'Px + x'Mx + u'Ru``. Its maximum over
the ball is a trust-region problem; by the S-lemma (one quadratic constraint, Slater's point ``z = 0``)
its Lagrangian dual is exact::

    max_{||z||^2 <= beta} g_l(z) = g0 + min_{lambda >= max(0, lambda_max(H)), lambda > lambda_max(H)}
                                        psi(lambda),   psi(lambda) = b' (lambda I - H)^-1 b + lambda beta

``psi`` is convex; every admissible ``lambda`` gives an *upper bound* of the maximum (weak duality), so
the margin computed at whatever ``lambda`` the 1-D search returns is sound, and at the minimiser it is
exact. The margin of (*) at ``u`` is ``-max_l max_z g_l(z)`` (``>= 0``: certified). Derivation in
``docs/modelling.md`` ("Certified applied input").

**A shifted ball** (``rd_lmpc.certify_ball = "error"``): (*) for every ``z`` with ``||z - z_c||^2 <= rho``
(the neighbours' estimation-error ball around ``z_c = z_hat``) instead of ``||z||^2 <= beta``. With
``z = z_c + w``, ``g_l`` is the same kind of quadratic in ``w``: ``H`` unchanged, ``b = D'P c - alpha gamma z_c``
and ``g0 = c'Pc - alpha gamma ||z_c||^2 - (1 - alpha beta) x'Px + x'Mx + u'Ru`` with ``c = A x + B u + D z_c``,
and ``rho`` in place of ``beta`` as the ball's radius (``beta`` stays where (*) has it). ``docs/modelling.md``,
"Certifying on the estimation-error ball".
"""

from __future__ import annotations

import math

import numpy as np

from ..plant.validate import Array
from .lapack import ROW_SUM_MAX, row_sum

#: Newton steps on the secular equation; it converges quadratically from the left of the root, so a
#: handful suffices, and a non-converged ``lambda`` still gives a sound (slightly loose) margin.
NEWTON_STEPS = 30
#: Newton stops once ``||z(lambda)||^2 <= beta (1 + NEWTON_RTOL)``: the dual is then within
#: ``~beta * NEWTON_RTOL^2``-order of its minimum (psi is flat there), far below round-off of the margin.
NEWTON_RTOL = 1e-10
#: Relative step off ``lambda_max(H)`` where the dual is evaluated when the optimum sits on that pole
#: (the interior or "hard" case): keeps ``psi`` finite, and any admissible lambda is an upper bound.
POLE_OFFSET = 1e-12


def worst_case_excess(
    P: Array,
    gamma: float,
    alpha: float,
    beta: float,
    M: Array,
    R: Array,
    ABD: tuple[Array, Array, Array],
    x: Array,
    u: Array,
    ball: tuple[Array, float] | None = None,
) -> tuple[Array, Array]:
    """Per vertex, an upper bound of ``max_{||z||^2 <= beta} g_l(z)`` (or over ``ball``) and the scale
    (:func:`dual_bound`)."""
    excess, scale, _ = dual_bound(P, gamma, alpha, beta, M, R, ABD, x, u, ball)
    return excess, scale


def dual_bound(
    P: Array,
    gamma: float,
    alpha: float,
    beta: float,
    M: Array,
    R: Array,
    ABD: tuple[Array, Array, Array],
    x: Array,
    u: Array,
    ball: tuple[Array, float] | None = None,
) -> tuple[Array, Array, Array]:
    """Per vertex, an upper bound (exact at convergence) of ``max_{||z||^2 <= beta} g_l(z)``, and the scale.

    ``ABD``: the vertices' ``A, B, D`` stacked ``(L, n, n)``, ``(L, n, m)``, ``(L, n, p)``. Returns
    ``(excess (L,), scale, lam (L,))`` where ``scale = x'Px + x'Mx + u'Ru + alpha gamma beta + max_l c_l'Pc_l``
    is the size of the terms summed (for a relative tolerance on round-off) and ``lam`` the multipliers
    the bound was evaluated at (``inf`` without neighbours).
    """
    return InputCertifier(ABD, M, R).bound(P, gamma, alpha, beta, x, u, ball)


class InputCertifier:
    """:func:`dual_bound` for one agent, keeping what depends on ``P`` alone and on ``(P, x)``.

    The eigendecomposition of ``D_l'P D_l`` and ``V_l' D_l' P`` change only when the certificate's ``P``
    does (with ``lmi_reuse``, rarely), and each step evaluates two inputs (the law's and the QP's) at
    the same estimate ``x``: the terms of ``x`` alone (``A_l x``, ``x'Px``, ``x'Mx``) are kept for the
    last ``(P, x)``. Each is the value the uncached expression computes (the same operations on the same
    operands), so a step's result does not depend on what came before (``tests/test_certify.py``).
    """

    def __init__(self, ABD: tuple[Array, Array, Array], M: Array, R: Array) -> None:
        self.As, self.Bs, self.Ds = (np.asarray(a, dtype=float) for a in ABD)
        self.M, self.R = np.asarray(M, dtype=float), np.asarray(R, dtype=float)
        self._key: bytes | None = None
        self._h: tuple[Array, Array, Array] = (np.zeros(0), np.zeros(0), np.zeros(0))
        self._Vt = np.zeros(0)  # V' of the same decomposition (the shifted ball's centre in its basis)
        self._x_key: tuple[bytes, bytes] | None = None
        self._x_terms: tuple = ()
        self._zc_key: bytes | None = None
        self._zc_terms: tuple = ()
        self._shift_key: tuple | None = None
        self._shift: tuple = ()

    def _of_P(self, P: Array) -> tuple[Array, Array, Array]:
        """``(Ps, Lambda_0 (L, p), V' D' P (L, p, n))``: ``Ps = (P + P')/2`` and the decomposition
        ``V Lambda_0 V' = D_l'P D_l``, kept for the last ``P`` (keyed by its bits).

        ``D'PD`` is decomposed once per ``P`` and shifted by ``-alpha gamma`` per call (same eigenvectors):
        with ``lmi_reuse`` ``P`` stays while ``alpha = alpha beta / beta`` changes every step.
        """
        key = P.tobytes()
        if key != self._key:
            Ps = 0.5 * (P + P.T)
            Ds = self.Ds
            if Ds.shape[2]:
                DP = Ds.transpose(0, 2, 1) @ Ps  # (L, p, n)
                H0 = DP @ Ds
                lam0, V = np.linalg.eigh(0.5 * (H0 + H0.transpose(0, 2, 1)))
                self._h, self._Vt = (Ps, lam0, V.transpose(0, 2, 1) @ DP), V.transpose(0, 2, 1)
            else:
                self._h = (Ps, np.zeros((len(Ds), 0)), np.zeros((len(Ds), 0, Ds.shape[1])))
            self._key = key
            self._x_key = self._zc_key = self._shift_key = None
        return self._h

    def _of_x(self, Ps: Array, x: Array) -> tuple:
        """``(A_l x (L, n), x'Px, x'Mx)`` for the last ``x`` at this ``P``."""
        key = x.tobytes()
        if key != self._x_key:
            self._x_key, self._x_terms = key, (self.As @ x, float(x @ Ps @ x), x @ self.M @ x)
        return self._x_terms

    def _of_zc(self, zc: Array) -> tuple[Array, Array, float]:
        """``(D_l z_c (L, n), V' z_c (L, p), z_c'z_c)`` of a shifted ball's centre, for the last ``z_c`` at this ``P``
        (the law's and the QP's input are checked on the same ball)."""
        key = zc.tobytes()
        if key != self._zc_key:
            self._zc_key, self._zc_terms = key, (self.Ds @ zc, self._Vt @ zc, float(zc @ zc))
        return self._zc_terms

    def _of_shift(self, lam0: Array, ag: float, ball: tuple[Array, float] | None) -> tuple:
        """``(Lambda = Lambda_0 - ag (L, p), its rows as lists, ag V' z_c (L, p) or None, the ball's radius^2 or None)``
        for the last ``(ag, ball)`` at this ``P`` (the law's and the QP's input are checked at the same ``alpha gamma``
        on the same ball); :meth:`_of_zc` has seen this ball's centre."""
        key = (ag, None) if ball is None else (ag, self._zc_key, float(ball[1]))
        if key != self._shift_key:
            lam_H = lam0 - ag
            if ball is None:
                self._shift = (lam_H, lam_H.tolist(), None, None)
            else:  # a point (rho = 0): a tiny ball
                self._shift = (lam_H, lam_H.tolist(), ag * self._zc_terms[1], max(float(ball[1]), 1e-300))
            self._shift_key = key
        return self._shift

    def bound(
        self,
        P: Array,
        gamma: float,
        alpha: float,
        beta: float,
        x: Array,
        u: Array,
        ball: tuple[Array, float] | None = None,
    ) -> tuple[Array, Array, Array]:
        """``(excess, scale, lam)`` of :func:`dual_bound`; with ``ball = (z_c, rho)`` over ``||z - z_c||^2 <= rho``
        instead of ``||z||^2 <= beta`` (module docstring)."""
        r = self._bound(P, gamma, alpha, beta, x, u, ball)
        if type(r[0]) is list:  # the scalar path's
            return np.array(r[0]), np.asarray(r[1]), np.array(r[2])
        return r

    def margin(
        self,
        P: Array,
        gamma: float,
        alpha: float,
        beta: float,
        x: Array,
        u: Array,
        ball: tuple[Array, float] | None = None,
    ) -> float:
        """The margin of (*) at ``u``, ``-max_l excess_l`` of :meth:`bound` (``>= 0``: certified), the same bits,
        without its arrays on the scalar path (the maximum as ``np.maximum.reduce`` takes it, a NaN carried)."""
        out = self._bound(P, gamma, alpha, beta, x, u, ball)[0]
        if type(out) is not list:
            return -float(_max(out))
        top = out[0]
        for v in out[1:]:
            top = top if top >= v or top != top else v
        return -float(top)

    def _bound(
        self, P: Array, gamma: float, alpha: float, beta: float, x: Array, u: Array, ball: tuple[Array, float] | None
    ) -> tuple:
        """:meth:`bound`, the scalar path's as lists ``(excess, scale, lam)`` (:func:`_bound_scalar`)."""
        Ps, lam_H, c, bt2, radius, xPx, xMx, rows = self._terms_lists(P, gamma, alpha, x, u, ball)
        u = np.asarray(u, dtype=float)
        Pc = c @ Ps  # (L, n)
        if u.shape == (1,) and self.R.shape == (1, 1):  # u @ R @ u: two products of one term each, on floats
            u0 = float(u[0])
            stage = float(xMx + u0 * float(self.R[0, 0]) * u0)
        else:
            stage = float(xMx + u @ self.R @ u)
        L, n = c.shape
        p = self.Ds.shape[2]
        if L * p <= SCALAR_ENTRIES and 0 < p <= SCALAR_ROW and n <= SCALAR_ROW:
            zz = self._zc_terms[2] if ball is not None else 0.0  # _terms_lists saw this ball's centre
            try:
                return _bound_scalar(
                    Pc.tolist(), c.tolist(), rows, bt2.tolist(), xPx, stage, gamma, alpha, beta,
                    beta if ball is None else radius, None if ball is None else zz,
                )  # fmt: skip
            except (ZeroDivisionError, OverflowError, ValueError):
                pass
        return self._bound_array(Pc, c, lam_H, bt2, radius, xPx, stage, gamma, alpha, beta, ball)

    def _bound_array(
        self,
        Pc: Array,
        c: Array,
        lam_H: Array,
        bt2: Array | None,
        radius: float | None,
        xPx: float,
        stage: float,
        gamma: float,
        alpha: float,
        beta: float,
        ball: tuple[Array, float] | None,
    ) -> tuple[Array, Array, Array]:
        """The rest of :meth:`bound` on arrays, any size (:func:`_bound_scalar` on the chain's)."""
        cPc = _add(Pc * c, axis=1)
        g0 = cPc - (1.0 - alpha * beta) * xPx + stage
        scale = xPx + stage + abs(alpha * gamma * beta) + float(_max(cPc, initial=0.0))
        if self.Ds.shape[2] == 0:  # no neighbours: no z, (*) is KBM's decrease condition at u
            return g0, np.asarray(scale), np.full(len(g0), np.inf)
        if ball is not None:  # b = D'P c - alpha gamma z_c in the eigenbasis; the ball's radius rho in place of beta
            g0 = g0 - alpha * gamma * self._of_zc(np.asarray(ball[0], dtype=float))[2]
        radius = beta if ball is None else radius
        lam, d = _dual_minimiser(lam_H, bt2, radius)
        psi = _add(bt2 / d, axis=1) + lam * radius
        return g0 + psi, np.asarray(scale), lam

    def multipliers(
        self,
        P: Array,
        gamma: float,
        alpha: float,
        beta: float,
        x: Array,
        u: Array,
        ball: tuple[Array, float] | None = None,
    ) -> Array:
        """``lam`` of :meth:`bound` (the same bits) without the bound itself: what the QP's certified-input
        constraint takes from the law's input."""
        if self.Ds.shape[2] == 0:
            return np.full(len(self.As), np.inf)
        _, lam_H, _, bt2, radius, _, _, rows = self._terms_lists(P, gamma, alpha, x, u, ball)
        return _dual_minimiser(lam_H, bt2, radius if ball is not None else beta, rows, lam_only=True)[0]

    def _terms(
        self, P: Array, gamma: float, alpha: float, x: Array, u: Array, ball: tuple[Array, float] | None
    ) -> tuple:
        """``(Ps, Lambda (L, p), c (L, n), (V' b)^2 (L, p), the ball's radius^2 or None, x'Px, x'Mx)`` of
        (*) at ``(x, u)``: ``Lambda`` the eigenvalues of ``H_l = D_l'P D_l - alpha gamma I``, ``b = D'P c`` (minus
        ``alpha gamma z_c`` on a shifted ball)."""
        return self._terms_lists(P, gamma, alpha, x, u, ball)[:7]

    def _terms_lists(
        self, P: Array, gamma: float, alpha: float, x: Array, u: Array, ball: tuple[Array, float] | None
    ) -> tuple:
        """:meth:`_terms` and ``Lambda``'s rows as lists (None without neighbours): the terms of ``x``, the ball and
        ``alpha gamma`` come from the last call's when they are the same (:meth:`_of_x`, :meth:`_of_zc`,
        :meth:`_of_shift`), so the second input of a step computes only ``c`` and ``(V' b)^2``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        Ps, lam0, VDP = self._of_P(np.asarray(P, dtype=float))
        Ax, xPx, xMx = self._of_x(Ps, x)
        c = Ax + self.Bs @ u  # (L, n)
        if ball is not None and self.Ds.shape[2]:
            c = c + self._of_zc(np.asarray(ball[0], dtype=float))[0]
        if self.Ds.shape[2] == 0:
            return Ps, lam0, c, None, None, xPx, xMx, None
        lam_H, rows, agVz, radius = self._of_shift(lam0, alpha * gamma, ball)
        if ball is None:
            return Ps, lam_H, c, (VDP @ c[:, :, None])[:, :, 0] ** 2, None, xPx, xMx, rows  # (V' D' P c)^2
        return Ps, lam_H, c, ((VDP @ c[:, :, None])[:, :, 0] - agVz) ** 2, radius, xPx, xMx, rows


def _bound_scalar(
    Pc: list,
    c: list,
    lam_H: list,
    bt2: list,
    xPx: float,
    stage: float,
    gamma: float,
    alpha: float,
    beta: float,
    radius: float,
    zz: float | None,
) -> tuple[list[float], float, list[float]]:
    """What :meth:`InputCertifier.bound` computes from ``P c`` and the dual's data, on Python floats for the chain's
    sizes (two vertices, two neighbour states): each array operation there is the same IEEE operation per entry
    here, the row sums in numpy's order (:func:`~rdlmpc.agents.lapack.row_sum`) and ``np.maximum``'s NaN rule, so
    the same bits (``tests/test_certify.py``). ``zz``: the shifted ball's ``z_c' z_c`` (None: the beta-ball).
    Raises on a division by zero or an overflow, which numpy would carry as inf or NaN: the caller then runs the
    array version."""  # fmt: skip
    cPc = [row_sum([a * b for a, b in zip(pr, cr)]) for pr, cr in zip(Pc, c)]
    k = (1.0 - alpha * beta) * xPx
    g0 = [v - k + stage for v in cPc]
    top = 0.0  # np.maximum.reduce(cPc, initial=0.0): a NaN carried
    for v in cPc:
        top = top if top >= v or top != top else v
    scale = xPx + stage + abs(alpha * gamma * beta) + float(top)
    if zz is not None:
        agz = alpha * gamma * zz
        g0 = [v - agz for v in g0]
    lam, d = _dual_minimiser_scalar(lam_H, bt2, float(radius))
    out = [g + (row_sum([b / x for b, x in zip(bl, dl)]) + ll * radius) for g, bl, dl, ll in zip(g0, bt2, d, lam)]
    return out, scale, lam


def _dual_minimiser(
    lam_H: Array, bt2: Array, beta: float, rows: list | None = None, lam_only: bool = False
) -> tuple[Array, Array | None]:
    """``(lam, lam - Lambda)``: per vertex the minimiser of ``psi(lam) = sum bt2 / (lam - Lambda) + lam beta`` over
    ``lam >= max(0, lambda_max(H))`` strictly right of the pole (module docstring).

    On the chain's sizes (2 vertices, 2 neighbour states) the arrays hold four numbers, and numpy's per-call cost
    is most of the time: :func:`_dual_minimiser_scalar` does the same operations on Python floats, in the same
    order, so it returns the same bits (``tests/test_certify.py`` compares the two); anything it cannot do the
    same way (a division by zero, an overflow, a size it does not cover) goes to :func:`_dual_minimiser_array`.
    ``rows``: ``lam_H.tolist()`` when the caller has it; ``lam_only``: ``d`` is not wanted (None on the scalar path)."""
    L, p = lam_H.shape
    if L * p <= SCALAR_ENTRIES and 0 < p <= SCALAR_ROW:
        try:
            lam, d = _dual_minimiser_scalar(lam_H.tolist() if rows is None else rows, bt2.tolist(), float(beta))
        except (ZeroDivisionError, OverflowError, ValueError):
            pass
        else:
            return np.array(lam), None if lam_only else np.array(d)
    return _dual_minimiser_array(lam_H, bt2, beta)


#: The scalar path of :func:`_dual_minimiser`: at most this many ``(vertex, neighbour state)`` entries ...
SCALAR_ENTRIES = 32
#: ... and at most this many neighbour states per vertex (:func:`~rdlmpc.agents.lapack.row_sum`'s limit).
SCALAR_ROW = ROW_SUM_MAX


def _dual_minimiser_scalar(
    lam_H: list[list[float]], bt2: list[list[float]], beta: float
) -> tuple[list[float], list[list[float]]]:
    """:func:`_dual_minimiser_array` on Python floats: each array operation there is the same IEEE operation per
    entry here (``d**2`` is numpy's square, ``d * d``; ``d**3`` its ``pow``, as Python's), and a vertex that needs
    no step keeps its ``lam`` (there ``lam + 0.0``). Raises on a division by zero or an overflow, which numpy
    would carry as inf or NaN: the caller then runs the array version."""
    lam = []
    for row in lam_H:
        top = row[-1]
        lo = top if not 0.0 > top else 0.0  # np.maximum(top, 0.0), NaN kept
        a = abs(lo)
        v = lo + POLE_OFFSET * (a if not 1.0 > a else 1.0)
        nxt = math.nextafter(top, math.inf)
        lam.append(v if not nxt > v else nxt)
    sb = math.sqrt(beta)
    tol = beta * (1.0 + NEWTON_RTOL)
    # The array version steps every vertex until none needs a step; a vertex's steps depend on its own row alone and
    # one that needs none keeps its lam (and so needs none after), so each vertex is iterated to the same end alone.
    d = []
    for i, (row, bi) in enumerate(zip(lam_H, bt2)):
        li = lam[i]
        if len(row) == len(bi) and len(row) in _NEWTON_UNROLLED:  # the chain's links: the loop below written out
            lam[i], di = _NEWTON_UNROLLED[len(row)](li, row, bi, tol, sb)
            d.append(di)
            continue
        for _ in range(NEWTON_STEPS):
            di = [li - e for e in row]
            n2 = row_sum([b / (x * x) for b, x in zip(bi, di)])
            if not n2 > tol:
                break
            nz = math.sqrt(n2)
            dn2 = -2.0 * row_sum([b / x**3 for b, x in zip(bi, di)])
            phi = 1.0 / nz - 1.0 / sb
            dphi = -0.5 * dn2 / nz**3
            step = -phi / (dphi if dphi > 0 else 1.0)
            li = li + (step if not 0.0 > step else 0.0)
        else:  # not converged: d at the last iterate
            di = [li - e for e in row]
        lam[i] = li
        d.append(di)
    return lam, d


def _newton4(li: float, row: list[float], bi: list[float], tol: float, sb: float) -> tuple[float, list[float]]:
    """One vertex's Newton iterations of :func:`_dual_minimiser_scalar` for four neighbour states: the same
    operations in the same order (:func:`~rdlmpc.agents.lapack.row_sum`'s left-to-right sum of four terms), without
    the lists and calls per iteration (``tests/test_certify.py``)."""
    e0, e1, e2, e3 = row
    b0, b1, b2, b3 = bi
    for _ in range(NEWTON_STEPS):
        x0, x1, x2, x3 = li - e0, li - e1, li - e2, li - e3
        n2 = b0 / (x0 * x0) + b1 / (x1 * x1) + b2 / (x2 * x2) + b3 / (x3 * x3)
        if not n2 > tol:
            break
        nz = math.sqrt(n2)
        dn2 = -2.0 * (b0 / x0**3 + b1 / x1**3 + b2 / x2**3 + b3 / x3**3)
        phi = 1.0 / nz - 1.0 / sb
        dphi = -0.5 * dn2 / nz**3
        step = -phi / (dphi if dphi > 0 else 1.0)
        li = li + (step if not 0.0 > step else 0.0)
    else:  # not converged: d at the last iterate
        x0, x1, x2, x3 = li - e0, li - e1, li - e2, li - e3
    return li, [x0, x1, x2, x3]


def _newton2(li: float, row: list[float], bi: list[float], tol: float, sb: float) -> tuple[float, list[float]]:
    """:func:`_newton4` for two neighbour states (the chain's end links)."""
    e0, e1 = row
    b0, b1 = bi
    for _ in range(NEWTON_STEPS):
        x0, x1 = li - e0, li - e1
        n2 = b0 / (x0 * x0) + b1 / (x1 * x1)
        if not n2 > tol:
            break
        nz = math.sqrt(n2)
        dn2 = -2.0 * (b0 / x0**3 + b1 / x1**3)
        phi = 1.0 / nz - 1.0 / sb
        dphi = -0.5 * dn2 / nz**3
        step = -phi / (dphi if dphi > 0 else 1.0)
        li = li + (step if not 0.0 > step else 0.0)
    else:  # not converged: d at the last iterate
        x0, x1 = li - e0, li - e1
    return li, [x0, x1]


#: The written-out Newton iterations of :func:`_dual_minimiser_scalar` by the number of neighbour states.
_NEWTON_UNROLLED = {2: _newton2, 4: _newton4}


def _dual_minimiser_array(lam_H: Array, bt2: Array, beta: float) -> tuple[Array, Array]:
    """:func:`_dual_minimiser` on arrays, any size."""
    top = lam_H[:, -1]
    lo = np.maximum(top, 0.0)
    lam = lo + POLE_OFFSET * np.maximum(1.0, np.abs(lo))
    lam = np.maximum(lam, np.nextafter(top, np.inf))  # strictly right of the pole
    # psi'(lam) = beta - sum bt2 / (lam - Lambda)^2; if >= 0 at the left end, the minimiser is there.
    # Otherwise Newton on phi(lam) = 1/||z(lam)|| - 1/sqrt(beta) (Moré-Sorensen), which is concave and
    # increasing, so from the left of the root every iterate stays left of it and increases.
    sb = np.sqrt(beta)
    # This version takes what overflows on Python floats (the scalar path hands it over), and a point ball
    # (beta 1e-300) makes the steps huge: bt2 / d^2 = inf is ||z|| = inf (need, and phi = -1/sqrt(beta): a step
    # of 1/sqrt(beta) right), d^3 = inf a zero term, and dphi nan or 0 takes the step with slope 1, as a
    # non-positive slope does. Those values are the answer, not an accident: numpy is not to warn of them.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for _ in range(NEWTON_STEPS):
            d = lam[:, None] - lam_H
            n2 = _add(bt2 / d**2, axis=1)
            need = n2 > beta * (1.0 + NEWTON_RTOL)
            if not need.any():
                break
            nz = np.sqrt(n2)
            dn2 = -2.0 * _add(bt2 / d**3, axis=1)  # d ||z||^2 / d lam
            phi = 1.0 / nz - 1.0 / sb
            dphi = -0.5 * dn2 / nz**3
            step = np.where(need, -phi / np.where(dphi > 0, dphi, 1.0), 0.0)
            lam = lam + np.maximum(step, 0.0)
        else:  # not converged: d at the last iterate (after a break, the d of the test is that one)
            d = lam[:, None] - lam_H
    return lam, d


#: ``np.sum`` and ``np.max`` are these reductions behind a dispatch layer; called directly, the same values
_add, _max = np.add.reduce, np.maximum.reduce


def input_margin(
    P: Array,
    gamma: float,
    alpha: float,
    beta: float,
    M: Array,
    R: Array,
    ABD: tuple[Array, Array, Array],
    x: Array,
    u: Array,
    ball: tuple[Array, float] | None = None,
) -> tuple[float, float]:
    """``(margin, scale)``: ``margin = -max_l max_{||z||^2 <= beta} g_l(z)`` at input ``u`` (>= 0: (*) holds);
    with ``ball = (z_c, rho)`` over ``||z - z_c||^2 <= rho`` (``certify_ball = "error"``)."""
    excess, scale = worst_case_excess(P, gamma, alpha, beta, M, R, ABD, x, u, ball)
    return -float(np.max(excess)), float(scale)
