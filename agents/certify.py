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
"""

from __future__ import annotations

import numpy as np

from ..plant.system import Array

#: Newton steps on the secular equation; it converges quadratically from the left of the root, so a
#: handful suffices, and a non-converged ``lambda`` still gives a sound (slightly loose) margin.
NEWTON_STEPS = 30
#: Relative step off ``lambda_max(H)`` where the dual is evaluated when the optimum sits on that pole
#: (the interior or "hard" case): keeps ``psi`` finite, and any admissible lambda is an upper bound.
POLE_OFFSET = 1e-12


def worst_case_excess(P: Array, gamma: float, alpha: float, beta: float, M: Array, R: Array,
                      ABD: tuple[Array, Array, Array], x: Array, u: Array) -> tuple[Array, Array]:
    """Per vertex, an upper bound of ``max_{||z||^2 <= beta} g_l(z)`` and the scale (:func:`dual_bound`)."""
    excess, scale, _ = dual_bound(P, gamma, alpha, beta, M, R, ABD, x, u)
    return excess, scale


def dual_bound(P: Array, gamma: float, alpha: float, beta: float, M: Array, R: Array,
               ABD: tuple[Array, Array, Array], x: Array, u: Array) -> tuple[Array, Array, Array]:
    """Per vertex, an upper bound (exact at convergence) of ``max_{||z||^2 <= beta} g_l(z)``, and the scale.

    ``ABD``: the vertices' ``A, B, D`` stacked ``(L, n, n)``, ``(L, n, m)``, ``(L, n, p)``. Returns
    ``(excess (L,), scale, lam (L,))`` where ``scale = x'Px + x'Mx + u'Ru + alpha gamma beta + max_l c_l'Pc_l``
    is the size of the terms summed (for a relative tolerance on round-off) and ``lam`` the multipliers
    the bound was evaluated at (``inf`` without neighbours).
    """
    As, Bs, Ds = ABD
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    Ps = 0.5 * (P + P.T)
    c = As @ x + Bs @ u  # (L, n)
    Pc = c @ Ps  # (L, n)
    cPc = np.einsum("li,li->l", Pc, c)
    xPx = float(x @ Ps @ x)
    stage = float(x @ M @ x + u @ R @ u)
    g0 = cPc - (1.0 - alpha * beta) * xPx + stage
    scale = xPx + stage + abs(alpha * gamma * beta) + float(np.max(cPc, initial=0.0))
    p = Ds.shape[2]
    if p == 0:  # no neighbours: no z, (*) is KBM's decrease condition at u
        return g0, np.asarray(scale), np.full(len(g0), np.inf)
    H = np.einsum("lji,jk,lkm->lim", Ds, Ps, Ds) - alpha * gamma * np.eye(p)
    b = np.einsum("lji,lj->li", Ds, Pc)  # D' P c
    lam_H, V = np.linalg.eigh(0.5 * (H + H.transpose(0, 2, 1)))
    bt2 = np.einsum("lji,lj->li", V, b) ** 2  # (V' b)^2
    top = lam_H[:, -1]
    lo = np.maximum(top, 0.0)
    lam = lo + POLE_OFFSET * np.maximum(1.0, np.abs(lo))
    lam = np.maximum(lam, np.nextafter(top, np.inf))  # strictly right of the pole
    # psi'(lam) = beta - sum bt2 / (lam - Lambda)^2; if >= 0 at the left end, the minimiser is there.
    # Otherwise Newton on phi(lam) = 1/||z(lam)|| - 1/sqrt(beta) (Moré-Sorensen), which is concave and
    # increasing, so from the left of the root every iterate stays left of it and increases.
    sb = np.sqrt(beta)
    for _ in range(NEWTON_STEPS):
        d = lam[:, None] - lam_H
        n2 = np.sum(bt2 / d**2, axis=1)
        need = n2 > beta * (1.0 + 1e-14)
        if not need.any():
            break
        nz = np.sqrt(n2)
        dn2 = -2.0 * np.sum(bt2 / d**3, axis=1)  # d ||z||^2 / d lam
        phi = 1.0 / nz - 1.0 / sb
        dphi = -0.5 * dn2 / nz**3
        step = np.where(need, -phi / np.where(dphi > 0, dphi, 1.0), 0.0)
        lam = lam + np.maximum(step, 0.0)
    d = lam[:, None] - lam_H
    psi = np.sum(bt2 / d, axis=1) + lam * beta
    return g0 + psi, np.asarray(scale), lam


def input_margin(P: Array, gamma: float, alpha: float, beta: float, M: Array, R: Array,
                 ABD: tuple[Array, Array, Array], x: Array, u: Array) -> tuple[float, float]:
    """``(margin, scale)``: ``margin = -max_l max_{||z||^2 <= beta} g_l(z)`` at input ``u`` (>= 0: (*) holds)."""
    excess, scale = worst_case_excess(P, gamma, alpha, beta, M, R, ABD, x, u)
    return -float(np.max(excess)), float(scale)
