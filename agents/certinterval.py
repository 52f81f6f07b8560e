"""The certified set of a single input as an interval: (*) of the math notes for one input (``m = 1``).

Each vertex's cone ``||c_l + T_l u|| <= 1`` of the ``soc`` form (:func:`~rdlmpc.agents.qpproblem.qp_problem`)
is, for one input, a quadratic ``a u^2 + 2 b u + c <= 0`` whose roots bound an interval of ``u``; the certified
set is their intersection over the vertices. :func:`interval_of` computes it from the cones,
:func:`interval_ends` from the stacked terms that :meth:`~rdlmpc.agents.horizon_qp.HorizonQP._interval`
forms without building the cones. ``lo > hi`` means no input is certified.
"""

from __future__ import annotations

import math

import numpy as np

from ..plant.validate import Array
from .lapack import ROW_SUM_MAX, row_sum

#: ``np.sum`` and ``np.max`` without their dispatch layer (the same reductions, the same values)
_add, _max = np.add.reduce, np.maximum.reduce
#: Room left in the ``soc`` form's right-hand side (normalised units, like the LMI's 1e-7), so that the
#: exact check of (*) passes with the solver's tolerance (1e-8) to spare.
CERT_SOC_MARGIN = 1e-7


def cones_interval(cones: dict[str, Array]) -> tuple[float, float]:
    """``[lo, hi]``: the ``u`` (one input) with ``||c_l + T_l u|| <= 1`` for every vertex ``l`` (``lo > hi``: none)."""
    return interval_of(
        [(T, cones["cert_c_" + key[len("cert_T_") :]]) for key, T in cones.items() if key.startswith("cert_T_")]
    )


def interval_of(cones: list[tuple[Array, Array]]) -> tuple[float, float]:
    """:func:`cones_interval` of the cones ``(T_l, c_l)`` in vertex order."""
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


def fixed_rows(GB: Array, yB: Array) -> tuple[list, list, list[float]]:
    """What :func:`interval_ends_scalar` takes of ``G B`` and ``V' D'P B``, terms of ``P`` alone that the caller keeps
    with them: both as lists and each vertex's ``(G B)'(G B)`` (the row sum :func:`interval_ends_array` makes)."""
    gb = GB.tolist()
    return gb, yB.tolist(), [row_sum([a * a for a in g]) for g in gb]


def interval_ends(
    GB: Array,
    gc: Array,
    yB: Array,
    yc: Array,
    lam: Array,
    tau: Array,
    R: float,
    s0: float,
    beta: float,
    fixed: tuple[list, list, list[float]] | None = None,
) -> tuple[float, float]:
    """The ends of :meth:`~rdlmpc.agents.horizon_qp.HorizonQP._interval` from its stacked terms (``lam`` the
    eigenvalues of ``D'PD - ag I`` per vertex, ``tau`` the multipliers asked for): by :func:`interval_ends_scalar`
    on the chain's sizes (a few numbers per vertex, where numpy's per-call cost is most of the time; the same
    operations in the same order, so the same bits, ``tests/test_certify.py``), else, or when that meets a
    division by zero, by :func:`interval_ends_array`. ``fixed``: :func:`fixed_rows` of ``GB`` and ``yB``, when the
    caller keeps it."""
    L, n = GB.shape
    if n <= SCALAR_ROW and lam.shape[1] <= SCALAR_ROW and 0 < L <= SCALAR_VERTICES:
        gb, yb, gg = fixed_rows(GB, yB) if fixed is None else fixed
        try:
            return interval_ends_scalar(
                gb, gc.tolist(), yb, yc.tolist(), lam.tolist(), tau.tolist(), float(R), float(s0), float(beta), gg
            )
        except (ZeroDivisionError, OverflowError, ValueError):
            pass
    return interval_ends_array(GB, gc, yB, yc, lam, tau, R, s0, beta)


#: The scalar path of :func:`interval_ends`: rows (states, neighbour states) of at most this many entries
#: (:func:`~rdlmpc.agents.lapack.row_sum`'s limit) ...
SCALAR_ROW = ROW_SUM_MAX
#: ... and at most this many vertices.
SCALAR_VERTICES = 16


def interval_ends_scalar(
    GB: list,
    gc: list,
    yB: list,
    yc: list,
    lam: list,
    tau: list,
    R: float,
    s0: float,
    beta: float,
    gg: list[float] | None = None,
) -> tuple[float, float]:
    """:func:`interval_ends_array` on Python floats, entry by entry (``np.maximum`` as ``a if a >= b or a != a
    else b``, which also carries NaN). ``gg``: each row's ``GB . GB`` (:func:`fixed_rows`; computed if not given).
    Raises on a division by zero or a non-finite end (numpy's inf or NaN there): the caller then runs the array
    version."""
    if gg is None:
        gg = [row_sum([a * a for a in g]) for g in GB]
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
        rr = s0 - t * beta - CERT_SOC_MARGIN
        # the row sums of the array version, each left to right (row_sum's order), in one pass per kind of row
        gc_ = cc = yy = yc_ = ycc = 0.0
        first = True
        for a, b in zip(g, c):
            if first:
                gc_, cc, first = a * b, b * b, False
            else:
                gc_, cc = gc_ + a * b, cc + b * b
        first = True
        for a, b, e in zip(y, yl, ll):
            e = t - e
            if first:
                yy, yc_, ycc, first = a * a / e, a * b / e, b * b / e, False
            else:
                yy, yc_, ycc = yy + a * a / e, yc_ + a * b / e, ycc + b * b / e
        A = gg[l] + R + yy
        B = gc_ + yc_
        C = cc + ycc - rr
        disc = B * B - A * C
        if not (fin(disc) and rr > 0 and disc >= 0):
            return np.inf, -np.inf
        r = math.sqrt(disc)
        a, b = (-B - r) / A, (-B + r) / A
        if not (fin(a) and fin(b)):  # numpy's reductions carry NaN, which these comparisons would not
            raise ValueError("interval end not finite")
        lo, hi = (a if a > lo or l == 0 else lo), (b if b < hi or l == 0 else hi)
    return float(lo), float(hi)


def interval_ends_array(
    GB: Array, gc: Array, yB: Array, yc: Array, lam: Array, tau: Array, R: float, s0: float, beta: float
) -> tuple[float, float]:
    """:func:`interval_ends` on arrays, any size."""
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
