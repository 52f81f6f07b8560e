"""Ellipsoidal bounds of the estimation error that the polytopic model error adds (docs/modelling.md).

The filters of :mod:`~rdlmpc.agents.dkf` predict on the nominal model ``(A0, B0, D0)``; the plant
steps at ``A(lambda) = sum_l lambda_l A_l`` with ``lambda(k)`` anywhere in the simplex. The
prediction error then has a part no covariance describes: ``d = sum_l lambda_l delta_l`` with
``delta_l = (A_l - A0) x + (B_l - B0) u + (D_l - D0) z``. The filters carry it as a deterministic
set, the ellipsoid ``Ell(Pi) = {Pi^1/2 w : ||w|| <= 1}`` (``docs/modelling.md``, "The estimation
error under model uncertainty"); this module has the set arithmetic and nothing else.

* :func:`minkowski_outer`: ``Ell(S_1) + ... + Ell(S_k)`` is inside ``Ell(sum_i S_i / p_i)`` for any
  ``p_i > 0`` summing to 1; ``p_i`` proportional to ``sqrt(tr S_i)`` minimises the trace
  (Kurzhanski and Valyi 1997, section 2.7; Schweppe 1968 for two).
* :func:`hull_shape`: an ellipsoid around the origin holding ``conv{delta_l}``.
* :class:`ModelSpread`: the vertices' differences from the nominal model, and the step of ``Pi``.
"""

from __future__ import annotations

import math

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array
from . import lapack

#: The confidence of the error sets a filter builds when it is given none (``rd_lmpc.confidence``'s default).
DEFAULT_CONFIDENCE = 0.99


def chi2_quantile(confidence: float, dof: int) -> float:
    """``q`` with ``P(chi2_dof <= q) = confidence``; 0 for ``confidence = 0`` or no degrees of freedom."""
    if confidence <= 0.0 or dof <= 0:
        return 0.0
    from scipy.special import chdtri  # scipy.special, not scipy.stats: a fraction of the import time

    return float(chdtri(dof, 1.0 - confidence))


#: A vertex difference whose every entry is at most this (relative to the nominal matrices' size) is
#: taken as no model error: the nominal model is the vertices' mean, and rounding leaves ~1e-16 behind.
SPREAD_RTOL = 1e-13


def minkowski_outer(shapes: list[Array]) -> Array:
    """A shape ``S`` with ``Ell(S_1) + ... + Ell(S_k)`` inside ``Ell(S)``: ``S = sum_i S_i / p_i``,
    ``p_i = sqrt(tr S_i) / sum_j sqrt(tr S_j)`` (the trace-minimal choice of the family).

    By the support function: ``sum_i sqrt(a' S_i a) = sum_i sqrt(p_i) sqrt(a' S_i a / p_i) <=
    sqrt(a' S a)`` (Cauchy-Schwarz, ``sum p_i = 1``), for every direction ``a``. Shapes of zero trace
    (a point at the origin) are left out; none left gives zeros.
    """
    roots = [math.sqrt(max(_trace(S), 0.0)) for S in shapes]
    total = sum(roots)
    out = None
    for S, r in zip(shapes, roots):
        if r > 0.0:
            out = S * (total / r) if out is None else out + S * (total / r)
    if out is None:
        return np.zeros_like(shapes[0], dtype=float)
    return 0.5 * (out + out.T)


def _trace(S: Array) -> float:
    """``tr S`` (by ``item``: for the step's small matrices a fraction of ``ndarray.trace``'s cost)."""
    n = S.shape[0]
    if n <= 4:
        return sum(S.item(i * (n + 1)) for i in range(n))
    return float(S.trace())


def hull_parts(deltas: Array) -> list[Array]:
    """Shapes whose Minkowski sum holds ``conv{delta_l}``: ``[m m', h h']`` for two vertices (the segments
    ``[-m, m] + [-h, h]`` hold ``m +- h``), ``[sum_l delta_l delta_l']`` otherwise (:func:`hull_shape`).
    Summed with the other shapes of a step in one :func:`minkowski_outer`, at least as tight (in trace) as
    the hull's own ellipsoid summed with them."""
    if deltas.shape[0] == 2:
        m = 0.5 * (deltas[0] + deltas[1])
        h = 0.5 * (deltas[0] - deltas[1])
        return [np.outer(m, m), np.outer(h, h)]
    return [deltas.T @ deltas]


def hull_shape(deltas: Array) -> Array:
    """``W`` with ``conv{delta_l}`` inside ``Ell(W)``; ``deltas`` ``(L, n)``, one vertex difference a row.

    An origin-centred ellipsoid is convex, so it holds the hull iff it holds each ``delta_l``.
    ``W = sum_l delta_l delta_l'`` does: ``delta_k' W^+ delta_k = (Delta^+ Delta)_kk <= 1``. For two
    vertices the midpoint ``m`` and half-difference ``h`` (``delta = m +- h``) give the tighter
    ``(1 + 1/t) m m' + (1 + t) h h'``, ``t = |m| / |h|`` (trace ``(|m| + |h|)^2 <= 2(|m|^2 + |h|^2)``);
    ``h h'`` alone when the vertices are symmetric about the nominal model (``m = 0``).
    """
    if deltas.shape[0] == 2:
        m = 0.5 * (deltas[0] + deltas[1])
        h = 0.5 * (deltas[0] - deltas[1])
        nm, nh = math.sqrt(float(m @ m)), math.sqrt(float(h @ h))  # sqrt(tr m m'), sqrt(tr h h')
        if nm > 0.0 and nh > 0.0:  # minkowski_outer([m m', h h']), without forming the traces
            out = np.outer(m, m * ((nm + nh) / nm)) + np.outer(h, h * ((nm + nh) / nh))
            return 0.5 * (out + out.T)
        return np.outer(m, m) if nm > 0.0 else np.outer(h, h)
    return deltas.T @ deltas


def combined_shape(chi2: float, sigma: Array, pi: Array) -> Array:
    """``E E'`` with ``{e_s : e_s' sigma^-1 e_s <= chi2} + Ell(pi)`` inside ``Ell(E E')`` (:func:`minkowski_outer`)."""
    return minkowski_outer([chi2 * sigma, pi])


def shape_root(S: Array) -> Array:
    """The PSD square root of an error shape ``S`` (symmetric PSD), the certified set's ``E``.

    For 2 x 2 in closed form, ``(S + sqrt(det S) I) / sqrt(tr S + 2 sqrt(det S))``, by Cayley-Hamilton
    (``(S^1/2)^2 - tr(S^1/2) S^1/2 + det(S^1/2) I = 0``): cheaper, and not the same bits as
    :func:`rdlmpc.agents.lapack.sqrtm_psd`, which the cost weights use. Else by the eigendecomposition, with
    that function's arithmetic."""
    if S.shape == (2, 2):
        (a, b), (_, d) = S.tolist()
        return _root_2x2(a, b, d)
    w, v = lapack.eigh(np.asarray(S, dtype=float))
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def _root_2x2(a: float, b: float, d: float) -> Array:
    """:func:`shape_root` of ``[[a, b], [b, d]]``."""
    det = math.sqrt(max(a * d - b * b, 0.0))
    t = a + d + 2.0 * det
    if t <= 0.0:
        return np.zeros((2, 2))
    k = 1.0 / math.sqrt(t)
    return np.array([[(a + det) * k, b * k], [b * k, (d + det) * k]])


def combined_root(chi2: float, sigma: Array, pi: Array) -> Array:
    """``shape_root(combined_shape(chi2, sigma, pi))``, the certified set's ``E`` of every step.

    For 2 x 2 on Python floats: :func:`minkowski_outer`'s operations entry by entry, in its order (the traces by
    ``sum`` of the diagonal, as :func:`_trace`), so the same bits without its dozen numpy calls on four numbers
    (``tests/test_step_caches.py`` compares the two)."""
    if sigma.shape != (2, 2) or pi.shape != (2, 2):
        return shape_root(combined_shape(chi2, sigma, pi))
    (s11, s12), (s21, s22) = sigma.tolist()
    shapes = ((chi2 * s11, chi2 * s12, chi2 * s21, chi2 * s22), tuple(pi.ravel().tolist()))
    roots = [math.sqrt(max(sum((S[0], S[3])), 0.0)) for S in shapes]
    total = sum(roots)
    o = None
    for S, r in zip(shapes, roots):
        if r > 0.0:
            k = total / r
            t = (S[0] * k, S[1] * k, S[2] * k, S[3] * k)
            o = t if o is None else (o[0] + t[0], o[1] + t[1], o[2] + t[2], o[3] + t[3])
    if o is None:  # minkowski_outer's zeros, whose root is zero
        return np.zeros((2, 2))
    return _root_2x2(0.5 * (o[0] + o[0]), 0.5 * (o[1] + o[2]), 0.5 * (o[3] + o[3]))


def radius(chi2: float, sigmas: list[Array], pis: list[Array]) -> float:
    """A bound on ``||e||`` for the stacked errors ``e = (e_1, ..., e_J)``, ``e_j = e_s,j + e_d,j``, with the
    stacked ``e_s`` in ``{e : e' diag(sigma_j)^-1 e <= chi2}`` and each ``e_d,j`` in ``Ell(pi_j)``:
    ``sqrt(chi2 max_j lambda_max(sigma_j)) + sqrt(sum_j lambda_max(pi_j))`` (the triangle inequality)."""
    if not sigmas:
        return 0.0
    return radius_of(chi2, [lambda_max(S) for S in sigmas], [lambda_max(P) for P in pis])


def radius_of(chi2: float, sigma_lmax: list[float], pi_lmax: list[float]) -> float:
    """:func:`radius` from the matrices' largest eigenvalues (``sigma_lmax`` not empty)."""
    s = max(sigma_lmax)
    p = sum(pi_lmax)
    return math.sqrt(max(chi2 * s, 0.0)) + math.sqrt(max(p, 0.0))


def lambda_max(S: Array) -> float:
    """The largest eigenvalue of a symmetric ``S``: in closed form for 2 x 2 (the step's common size, where a
    LAPACK call costs more than the arithmetic), else ``eigvalsh``."""
    if S.shape == (2, 2):
        (a, b), (_, d) = S.tolist()
        return lambda_max_2x2(a, b, d)
    return float(lapack.eigvalsh(np.asarray(S, dtype=float))[-1])


def lambda_max_2x2(a: float, b: float, d: float) -> float:
    """:func:`lambda_max` of ``[[a, b], [b, d]]``."""
    h = 0.5 * (a - d)
    return 0.5 * (a + d) + math.sqrt(h * h + b * b)


class ModelSpread:
    """Agent ``i``'s vertex models' differences from its nominal model, and the step of ``Pi``.

    ``dA``, ``dB``, ``dD`` stack ``A_l - A0`` etc. over the vertices ``(L, n, .)``; ``spread_x`` and
    ``spread_z`` are ``max_l ||A_l - A0||_2`` and ``max_l ||D_l - D0||_2``: what multiplies the errors
    of the estimates the differences are evaluated at. ``any`` is False when every vertex is the
    nominal model (then ``Pi`` stays 0 and the filter is the one without this bound).
    """

    def __init__(self, nominal: AgentModel, vertices: tuple[AgentModel, ...]) -> None:
        self.dA = np.array([v.A - nominal.A for v in vertices]).reshape(len(vertices), *nominal.A.shape)
        self.dB = np.array([v.B - nominal.B for v in vertices]).reshape(len(vertices), *nominal.B.shape)
        self.dD = np.array([v.D - nominal.D for v in vertices]).reshape(len(vertices), *nominal.D.shape)
        scale = max(
            1.0,
            float(np.abs(nominal.A).max(initial=0.0)),
            float(np.abs(nominal.B).max(initial=0.0)),
            float(np.abs(nominal.D).max(initial=0.0)),
        )
        size = max(float(np.abs(d).max(initial=0.0)) for d in (self.dA, self.dB, self.dD))
        self.any = bool(vertices) and size > SPREAD_RTOL * scale
        self.spread_x = max((lapack.norm2(np.ascontiguousarray(d)) for d in self.dA), default=0.0)
        self.spread_z = max((lapack.norm2(np.ascontiguousarray(d)) for d in self.dD if d.size), default=0.0)
        self._eye = np.eye(nominal.A.shape[0])

    def deltas(self, x_hat: Array, u: Array, z_hat: Array) -> Array:
        """``delta_l`` at the estimates, ``(L, n)``: ``(A_l - A0) x_hat + (B_l - B0) u + (D_l - D0) z_hat``."""
        out = self.dA @ x_hat + self.dB @ u
        if z_hat.size:
            out = out + self.dD @ z_hat
        return out

    def disturbance_shapes(self, x_hat: Array, u: Array, z_hat: Array, r_x: float, r_z: float) -> list[Array]:
        """Shapes whose Minkowski sum holds ``d = sum_l lambda_l delta_l`` at the true ``x = x_hat + e``,
        ``z = z_hat + e_z`` with ``||e|| <= r_x``, ``||e_z|| <= r_z``: the hull of the ``delta_l`` at the
        estimates and the ball of radius ``spread_x r_x + spread_z r_z`` (``sum_l lambda_l (A_l - A0) e`` is at
        most ``max_l ||A_l - A0|| ||e||`` long, a convex combination)."""
        rho = self.spread_x * r_x + self.spread_z * r_z
        return [*hull_parts(self.deltas(x_hat, u, z_hat)), (rho * rho) * self._eye]


class WholeSpread:
    """The whole system's model error for a centralized filter (C-MPC): per agent ``i`` and vertex ``l``,
    ``dPhi_il = Phi(i at l, the others at the centre) - Phi0`` and ``dGam_il`` likewise.

    The whole ``A(lambda)`` is affine in each agent's weights separately (``System.whole``), so in discrete
    time ``Phi(lambda) - Phi0 = sum_i sum_l lambda_il dPhi_il`` exactly: agent ``i``'s share lies in the hull of
    ``dPhi_il x + dGam_il u`` (:func:`hull_shape`) and the shares add (:func:`minkowski_outer`). In continuous
    time the ZOH makes that sum first order in the spreads (``docs/modelling.md``). Built from the whole
    system's vertex count ``sum_i L_i``, not the ``prod_i L_i`` of its vertices.
    """

    def __init__(self, dPhi: list[Array], dGam: list[Array]) -> None:
        self.dPhi, self.dGam = dPhi, dGam
        scale = max(1.0, *(float(np.abs(d).max(initial=0.0)) for d in (*dPhi, *dGam)))
        size = max((float(np.abs(d).max(initial=0.0)) for d in (*dPhi, *dGam)), default=0.0)
        self.any = size > SPREAD_RTOL * scale
        #: ``sum_i max_l ||dPhi_il||_2``: what multiplies the estimate's error
        self.spread_x = sum(max(lapack.norm2(np.ascontiguousarray(d)) for d in P) for P in dPhi if len(P))

    def disturbance_shapes(self, x_hat: Array, u: Array, r_x: float) -> list[Array]:
        """Shapes whose Minkowski sum holds ``(Phi(lambda) - Phi0) x + (Gam(lambda) - Gam0) u`` at the true
        ``x = x_hat + e``, ``||e|| <= r_x``: each agent's hull at the estimate, and the ball of radius
        ``spread_x r_x``."""
        rho = self.spread_x * r_x
        out = [hull_shape(P @ x_hat + G @ u) for P, G in zip(self.dPhi, self.dGam)]
        return out + [(rho * rho) * np.eye(x_hat.shape[0])]
