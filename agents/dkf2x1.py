"""The filter of :mod:`~rdlmpc.agents.dkf` for two states and one output (the chain's links, and most others),
in Python floats.

On 2 x 2 arrays a numpy call costs more than its arithmetic, so these kernels take and give the entries as
floats: the same formulas as the numpy path, in the same order of operations on the same entries (only where
numpy's own result is an elementwise product or sum; the matrix products it makes with BLAS stay numpy's,
their rounding is BLAS's). Each kernel also hands back the floats it made, so the next one of the tick (and the
next tick's, for the filter's own covariance and model-error shape) starts from them instead of unpacking the
arrays again.

A symmetric 2 x 2 matrix is passed as its upper triangle ``(x11, x12, x22)``.
"""

from __future__ import annotations

import math

import numpy as np

from ..plant.validate import Array
from .modelerror import hull_shape

#: Eigenvalues of an innovation covariance below this are treated as exactly zero (:func:`~rdlmpc.agents.dkf.inv_psd`).
S_FLOOR = 1e-200

Sym = tuple[float, float, float]


def sym(S: Array) -> Sym:
    """The upper triangle of a 2 x 2 array, as floats."""
    (s11, s12), (_, s22) = S.tolist()
    return s11, s12, s22


def filtered_sets(
    x: tuple[float, float], s: Sym, p: Sym, e: float, c1: float, c2: float, r: float, k: float
) -> tuple[tuple[Array, Array, Array, Array], tuple[float, float, Sym, Sym]]:
    """:func:`~rdlmpc.agents.dkf.filtered_sets` of the prior ``x``, covariance ``s`` and model-error shape ``p``
    with innovation ``e``, output row ``(c1, c2)``, measurement variance ``r`` and ``k = 1 / chi2``:
    ``((x(k|k), Sigma(k|k), Pi(k|k), G), (G1, G2, Sigma(k|k), Pi(k|k)))``, the arrays and their floats.
    :func:`~rdlmpc.agents.dkf.inv_psd`'s floor is kept: an innovation variance at or below :data:`S_FLOOR`
    gives no gain."""
    s11, s12, s22 = s
    p11, p12, p22 = p
    g11, g12, g22 = s11 + k * p11, s12 + k * p12, s22 + k * p22
    a1, a2 = g11 * c1 + g12 * c2, g12 * c1 + g22 * c2  # Sigma_g C'
    S = c1 * a1 + c2 * a2 + r
    inv = 1.0 / S if S > S_FLOOR else 0.0
    G1, G2 = a1 * inv, a2 * inv
    # I - G C
    m11, m12, m21, m22 = 1.0 - G1 * c1, -G1 * c2, -G2 * c1, 1.0 - G2 * c2
    q = _congruence(m11, m12, m21, m22, s11, s12, s22)
    q = (q[0] + r * G1 * G1, q[1] + r * G1 * G2, q[2] + r * G2 * G2)
    o = _congruence(m11, m12, m21, m22, p11, p12, p22)
    x1, x2 = x
    # one array made, four views of it handed out: np.array from Python floats costs more than the arithmetic
    out = np.array((x1 + G1 * e, x2 + G2 * e, q[0], q[1], q[1], q[2], o[0], o[1], o[1], o[2], G1, G2))
    arrays = (out[:2], out[2:6].reshape(2, 2), out[6:10].reshape(2, 2), out[10:].reshape(2, 1))
    return arrays, (G1, G2, q, o)


def _congruence(f11: float, f12: float, f21: float, f22: float, x11: float, x12: float, x22: float) -> Sym:
    """``F X F'`` of a symmetric ``X``: its upper triangle."""
    t11, t12 = f11 * x11 + f12 * x12, f11 * x12 + f12 * x22
    t21, t22 = f21 * x11 + f22 * x12, f21 * x12 + f22 * x22
    return t11 * f11 + t12 * f12, t11 * f21 + t12 * f22, t21 * f21 + t22 * f22


def model_error_step(
    A: tuple[float, float, float, float],
    G1: float,
    G2: float,
    C: tuple[float, float],
    sigma: Sym,
    pi: Sym,
    Q_w: Sym,
    r: float,
    LRL: Sym,
    deltas: list[list[float]],
    rho: float,
) -> tuple[tuple[Array, Array], tuple[Sym, Sym]]:
    """``(Sigma(k+1|k), Pi(k+1|k))`` of :meth:`~rdlmpc.agents.dkf.DistributedKalmanFilter._model_error_step` for
    two states and one output with every neighbour's residual ``A_ij - L_ij C_j`` zero, and their floats: the
    same formulas, ``(A - LC) Sigma (A - LC)' + Q_w + r L L' + sum_j L_ij R_j L_ij'`` and the trace-minimal
    Minkowski sum of ``(A - LC) Pi (A - LC)'``, the hull of the ``deltas`` and the ball of radius ``rho``.
    ``A`` row by row, ``(G1, G2)`` the measurement update's gain (:func:`filtered_sets`), ``C`` the output row,
    ``deltas`` the vertex differences one a row (:func:`deltas`)."""
    a11, a12, a21, a22 = A
    L1, L2 = a11 * G1 + a12 * G2, a21 * G1 + a22 * G2
    c1, c2 = C
    f11, f12, f21, f22 = a11 - L1 * c1, a12 - L1 * c2, a21 - L2 * c1, a22 - L2 * c2
    s11, s12, s22 = sigma
    q11, q12, q22 = Q_w
    l11, l12, l22 = LRL
    n11, n12, n22 = _congruence(f11, f12, f21, f22, s11, s12, s22)
    n11, n12, n22 = n11 + q11 + r * L1 * L1 + l11, n12 + q12 + r * L1 * L2 + l12, n22 + q22 + r * L2 * L2 + l22
    p11, p12, p22 = pi
    shapes = [_congruence(f11, f12, f21, f22, p11, p12, p22)]
    d = deltas
    if len(d) == 2:  # hull_shape's two-vertex form: midpoint and half-difference
        m1, m2 = 0.5 * (d[0][0] + d[1][0]), 0.5 * (d[0][1] + d[1][1])
        h1, h2 = 0.5 * (d[0][0] - d[1][0]), 0.5 * (d[0][1] - d[1][1])
        shapes += [(m1 * m1, m1 * m2, m2 * m2), (h1 * h1, h1 * h2, h2 * h2)]
    else:
        (w11, w12), (_, w22) = hull_shape(np.array(d)).tolist()
        shapes.append((w11, w12, w22))
    shapes.append((rho * rho, 0.0, rho * rho))
    roots = [math.sqrt(max(x11 + x22, 0.0)) for x11, _, x22 in shapes]
    total = sum(roots)
    o11 = o12 = o22 = 0.0
    for (x11, x12, x22), root in zip(shapes, roots):
        if root > 0.0:
            k = total / root
            o11, o12, o22 = o11 + k * x11, o12 + k * x12, o22 + k * x22
    out = np.array((n11, n12, n12, n22, o11, o12, o12, o22))  # one array, two views (filtered_sets)
    out.flags.writeable = False  # the filter keeps these floats beside the arrays: the arrays must not change
    return (out[:4].reshape(2, 2), out[4:].reshape(2, 2)), ((n11, n12, n22), (o11, o12, o22))


def deltas(dA: Array, dB: list[list[float]], dD: Array, x_hat: Array, u0: float, z_hat: Array) -> list[list[float]]:
    """:meth:`~rdlmpc.agents.modelerror.ModelSpread.deltas` of one input ``u0`` as floats, a row per vertex:
    ``(dA x_hat + dB u0) + dD z_hat`` with ``dB`` the ``(L, n)`` input columns as floats (numpy's product by a
    one-element vector is the elementwise one added to a zero, as numpy's sum starts: ``0 * -1`` is ``+0`` there;
    the others stay numpy's)."""
    ax = (dA @ x_hat).tolist()
    out = [[a + (0.0 + b * u0) for a, b in zip(ra, rb)] for ra, rb in zip(ax, dB)]
    if z_hat.size:
        dz = (dD @ z_hat).tolist()
        out = [[a + c for a, c in zip(ra, rc)] for ra, rc in zip(out, dz)]
    return out


def predict(
    A: Array,
    x: Array,
    B: tuple[float, float],
    u0: float,
    L: Array,
    e0: float,
    A_ij: tuple[Array, ...],
    L_ij: tuple[tuple[float, float], ...],
    neighbours: tuple,
) -> Array:
    """``x(k+1|k)`` of eq. 28 for two states and one input and output per link, in numpy's order:
    ``((A x + B u) + L e)``, then per neighbour ``+ A_ij x_j + L_ij e_j``; ``A x`` and each ``A_ij x_j`` by numpy,
    the products by a one-element vector (``B u``, ``L e``, ``L_ij e_j``) elementwise added to a zero, as numpy's
    are (:func:`deltas`). ``B``, ``L_ij``
    as their two entries, ``neighbours`` the :class:`~rdlmpc.agents.dkf.NeighbourEstimate` of each ``A_ij``."""
    x1, x2 = (A @ x).tolist()
    b1, b2 = B
    L1, L2 = L.ravel().tolist()
    x1, x2 = (x1 + (0.0 + b1 * u0)) + (0.0 + L1 * e0), (x2 + (0.0 + b2 * u0)) + (0.0 + L2 * e0)
    for Aij, (l1, l2), nb in zip(A_ij, L_ij, neighbours):
        a1, a2 = (Aij @ nb.x_prior).tolist()
        ej = float(nb.innovation[0])
        x1, x2 = (x1 + a1) + (0.0 + l1 * ej), (x2 + a2) + (0.0 + l2 * ej)
    out = np.array((x1, x2))
    out.flags.writeable = False  # the filter's prior, sent as it is (LinkAgent.measure)
    return out
