"""The distributed Kalman filter of eq. 28-34, and the standard predictor it reduces to.

Agent ``i`` keeps the one-step-ahead prior ``x_i(k|k-1)`` and ``Sigma_i(k|k-1)`` of its own
link, on the nominal (polytope-centre) model of eq. 25. At tick ``k`` it needs, from every
neighbour ``j``, exactly the :class:`NeighbourEstimate` ``(x_j(k|k-1), e_j(k), Sigma_j(k|k-1))``;
with it (eq. 28)::

    x_i(k+1|k) = A_ii x_i(k|k-1) + B_i u_i(k) + sum_j A_ij x_j(k|k-1)
                 + L_ii e_i(k) + sum_j L_ij e_j(k)
    L_ii = A_ii Sigma_i C_i' (R_vi + C_i Sigma_i C_i')^-1                         (eq. 33)
    L_ij = A_ij C_j' (C_j C_j')^-1                                              (eq. 34)

Here ``A_ij`` is the per-agent discrete coupling block (``D_i``'s block for ``j``) and ``C_j``
the neighbour's own output matrix (any ``n_y[j] x n_x[j]`` with independent rows). For the
chain ``A_ij - L_ij C_j = 0``: the coupling uses the neighbour's measured angle.

Covariance, eq. 30, in two forms (math notes, section 4):

* ``"paper"``: ``A S A' + Q_w + sum_j A_ij S_j A_ij' + L C S C' L' + L R L' - (L C S A' + A S C' L')``
  (the paper's ``-2 L C S A'`` made symmetric);
* ``"consistent"``: the same own part, with each neighbour's term replaced by the error that is
  left after the ``L_ij`` correction: ``(A_ij - L_ij C_j) S_j (A_ij - L_ij C_j)' + L_ij R_vj L_ij'``.

Both use the neighbour's prior ``Sigma_j(k|k-1)`` (what it sends) where the paper writes
``Sigma_j(k-1|k-1)``. With every ``A_ij = 0`` both reduce to the Riccati recursion of the
standard Kalman predictor (:class:`KalmanPredictor`).

**Model error** (``docs/modelling.md``, "The estimation error under model uncertainty").
Given the agent's vertex models, the filter also carries ``Pi_i(k|k-1)``, the shape of an ellipsoid
``Ell(Pi) = {Pi^1/2 w : ||w|| <= 1}`` that holds the part of the prior error the polytopic model
error causes (:mod:`~rdlmpc.agents.modelerror`); ``Sigma`` keeps the noise's part, by the same
recursion (valid for any gain). Both gains, ``L_ii`` and the measurement update's, are then designed
on ``Sigma_g = Sigma + Pi / chi2_n(c)``: with model error and no process noise the gain no longer
collapses to zero. When every vertex is the nominal model ``Pi`` stays 0 and every step is the one
without it, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array, ConfigError
from .base import any_nonzero
from .modelerror import DEFAULT_CONFIDENCE, ModelSpread, WholeSpread, chi2_quantile, hull_shape, minkowski_outer, radius

COV_FORMS = ("paper", "consistent")
#: Covariance patterns each of the filter's caches keeps: its covariances depend on no measurement and
#: converge, to a cycle of a few bit patterns (docs/performance.md, "The control step"); a few more cost nothing.
COV_PATTERNS_KEPT = 4


@dataclass(frozen=True)
class NeighbourEstimate:
    """What agent ``j`` sends its neighbours at tick ``k`` (eq. 28-30)."""

    x_prior: Array  #: ``x_j(k|k-1)``, shape (n_x[j],)
    innovation: Array  #: ``y_j(k) - C_j x_j(k|k-1)``, shape (n_y[j],)
    sigma: Array  #: ``Sigma_j(k|k-1)``, shape (n_x[j], n_x[j])
    #: ``Pi_j(k|k-1)``, the model-error ellipsoid's shape (n_x[j], n_x[j]); None: no model error (zero)
    pi: Array | None = None


def filtered(x_prior: Array, sigma: Array, innovation: Array, C: Array, R_v: Array) -> Array:
    """Measurement update ``x(k|k) = x(k|k-1) + Sigma C' (C Sigma C' + R)^-1 e``.

    Agent ``i`` applies it to its own data and to each neighbour's, so both ``x_i(k|k)`` and
    ``z_i(k|k)`` reach the controller without any further message.
    """
    return x_prior + sigma @ C.T @ (inv_psd(C @ sigma @ C.T + R_v) @ innovation)


def filtered_cov(sigma: Array, C: Array, R_v: Array) -> Array:
    """Covariance of ``x(k|k)``'s error: ``Sigma - Sigma C' (C Sigma C' + R)^-1 C Sigma`` (the update above).

    What the certificate's estimation-error ellipsoids are built from (``docs/modelling.md``).
    """
    return _covariance_terms(sigma, C, R_v)[2]


def _covariance_terms(sigma: Array, C: Array, R_v: Array) -> tuple[Array, Array, Array]:
    """``(Sigma C', (C Sigma C' + R)^-1, filtered_cov(sigma, C, R_v))``: what :func:`filtered` and
    :func:`filtered_cov` share, computed once; a function of the covariance alone (the filter keeps it)."""
    G = sigma @ C.T
    S_inv = inv_psd(C @ sigma @ C.T + R_v)
    out = sigma - G @ S_inv @ G.T
    return G, S_inv, 0.5 * (out + out.T)


def has_pi(pi: Array | None) -> bool:
    """Whether a model-error shape is there and not zero (zero: the filter without it, bit for bit)."""
    return pi is not None and any_nonzero(pi)


def filtered_sets(
    x_prior: Array, sigma: Array, pi: Array, innovation: Array, C: Array, R_v: Array, chi2: float
) -> tuple[Array, Array, Array, Array]:
    """``(x(k|k), Sigma(k|k), Pi(k|k), G)`` of the measurement update with the model-error shape ``pi``.

    ``G = Sigma_g C' (C Sigma_g C' + R)^-1`` with ``Sigma_g = sigma + pi / chi2`` (the bound treated as a
    covariance for the gain's design only). The error after it is ``(I - G C) e - G v``, so for this (any)
    gain the noise part has covariance ``(I - G C) Sigma (I - G C)' + G R G'`` (Joseph) and the model-error
    part lies in ``Ell((I - G C) Pi (I - G C)')``.
    """
    if sigma.shape == (2, 2) and C.shape == (1, 2):
        return _filtered_sets_2x1(x_prior, sigma, pi, innovation, C, R_v, chi2)
    Sg = sigma + pi * (1.0 / chi2)
    SC = Sg @ C.T
    G = SC @ inv_psd(C @ SC + R_v)
    IGC = _eye(sigma.shape[0]) - G @ C
    s_f = IGC @ sigma @ IGC.T + G @ R_v @ G.T
    p_f = IGC @ pi @ IGC.T
    return x_prior + G @ innovation, 0.5 * (s_f + s_f.T), 0.5 * (p_f + p_f.T), G


def _filtered_sets_2x1(
    x_prior: Array, sigma: Array, pi: Array, innovation: Array, C: Array, R_v: Array, chi2: float
) -> tuple[Array, Array, Array, Array]:
    """:func:`filtered_sets` for two states and one output (the chain's, and most links'), in Python floats:
    the same formulas, without the ~30 numpy calls on 2 x 2 arrays that cost more than their arithmetic.
    :func:`inv_psd`'s floor is kept: an innovation variance at or below :data:`S_FLOOR` gives no gain."""
    (s11, s12), (_, s22) = sigma.tolist()
    (p11, p12), (_, p22) = pi.tolist()
    c1, c2 = C[0].tolist()
    r = float(R_v[0, 0])
    k = 1.0 / chi2
    g11, g12, g22 = s11 + k * p11, s12 + k * p12, s22 + k * p22
    a1, a2 = g11 * c1 + g12 * c2, g12 * c1 + g22 * c2  # Sigma_g C'
    S = c1 * a1 + c2 * a2 + r
    inv = 1.0 / S if S > S_FLOOR else 0.0
    G1, G2 = a1 * inv, a2 * inv
    # I - G C
    m11, m12, m21, m22 = 1.0 - G1 * c1, -G1 * c2, -G2 * c1, 1.0 - G2 * c2

    def congruence(x11: float, x12: float, x22: float) -> tuple[float, float, float]:
        """(I - GC) X (I - GC)' of a symmetric X: its upper triangle."""
        t11, t12 = m11 * x11 + m12 * x12, m11 * x12 + m12 * x22
        t21, t22 = m21 * x11 + m22 * x12, m21 * x12 + m22 * x22
        return t11 * m11 + t12 * m12, t11 * m21 + t12 * m22, t21 * m21 + t22 * m22

    q11, q12, q22 = congruence(s11, s12, s22)
    q11, q12, q22 = q11 + r * G1 * G1, q12 + r * G1 * G2, q22 + r * G2 * G2
    o11, o12, o22 = congruence(p11, p12, p22)
    e = float(innovation[0])
    x1, x2 = x_prior.tolist()
    # one array made, four views of it handed out: np.array from Python floats costs more than the arithmetic
    out = np.array((x1 + G1 * e, x2 + G2 * e, q11, q12, q12, q22, o11, o12, o12, o22, G1, G2))
    return out[:2], out[2:6].reshape(2, 2), out[6:10].reshape(2, 2), out[10:].reshape(2, 1)


def _model_error_step_2x1(
    A: Array, G: Array, C: Array, sigma: Array, pi: Array, Q_w: Array, r: float, LRL: Array, deltas: Array, rho: float
) -> tuple[Array, Array]:
    """``(Sigma(k+1|k), Pi(k+1|k))`` of :meth:`DistributedKalmanFilter._model_error_step` for two states and one
    output with every neighbour's residual ``A_ij - L_ij C_j`` zero, in Python floats (the same formulas:
    ``(A - LC) Sigma (A - LC)' + Q_w + r L L' + sum_j L_ij R_j L_ij'``, and the trace-minimal Minkowski sum of
    ``(A - LC) Pi (A - LC)'``, the hull of the ``deltas`` and the ball of radius ``rho``)."""
    (a11, a12), (a21, a22) = A.tolist()
    G1, G2 = G[:, 0].tolist()
    c1, c2 = C[0].tolist()
    L1, L2 = a11 * G1 + a12 * G2, a21 * G1 + a22 * G2
    f11, f12, f21, f22 = a11 - L1 * c1, a12 - L1 * c2, a21 - L2 * c1, a22 - L2 * c2

    def congruence(x11: float, x12: float, x22: float) -> tuple[float, float, float]:
        """(A - LC) X (A - LC)' of a symmetric X: its upper triangle."""
        t11, t12 = f11 * x11 + f12 * x12, f11 * x12 + f12 * x22
        t21, t22 = f21 * x11 + f22 * x12, f21 * x12 + f22 * x22
        return t11 * f11 + t12 * f12, t11 * f21 + t12 * f22, t21 * f21 + t22 * f22

    (s11, s12), (_, s22) = sigma.tolist()
    (q11, q12), (_, q22) = Q_w.tolist()
    (l11, l12), (_, l22) = LRL.tolist()
    n11, n12, n22 = congruence(s11, s12, s22)
    n11, n12, n22 = n11 + q11 + r * L1 * L1 + l11, n12 + q12 + r * L1 * L2 + l12, n22 + q22 + r * L2 * L2 + l22
    (p11, p12), (_, p22) = pi.tolist()
    shapes = [congruence(p11, p12, p22)]
    d = deltas.tolist()
    if len(d) == 2:  # hull_shape's two-vertex form: midpoint and half-difference
        m1, m2 = 0.5 * (d[0][0] + d[1][0]), 0.5 * (d[0][1] + d[1][1])
        h1, h2 = 0.5 * (d[0][0] - d[1][0]), 0.5 * (d[0][1] - d[1][1])
        shapes += [(m1 * m1, m1 * m2, m2 * m2), (h1 * h1, h1 * h2, h2 * h2)]
    else:
        (w11, w12), (_, w22) = hull_shape(deltas).tolist()
        shapes.append((w11, w12, w22))
    shapes.append((rho * rho, 0.0, rho * rho))
    roots = [math.sqrt(max(x11 + x22, 0.0)) for x11, _, x22 in shapes]
    total = sum(roots)
    o11 = o12 = o22 = 0.0
    for (x11, x12, x22), root in zip(shapes, roots):
        if root > 0.0:
            k = total / root
            o11, o12, o22 = o11 + k * x11, o12 + k * x12, o22 + k * x22
    out = np.array((n11, n12, n12, n22, o11, o12, o12, o22))  # one array, two views (_filtered_sets_2x1)
    return out[:4].reshape(2, 2), out[4:].reshape(2, 2)


_EYES: dict[int, Array] = {}


def _eye(n: int) -> Array:
    """``np.eye(n)``, made once per size (read-only)."""
    e = _EYES.get(n)
    if e is None:
        e = _EYES[n] = np.eye(n)
        e.flags.writeable = False
    return e


def _frozen(*arrays: Array) -> tuple[Array, ...]:
    """The arrays, read-only: a cache hands out the same objects again, so writing into one would change
    later results."""
    for a in arrays:
        a.flags.writeable = False
    return arrays


#: Eigenvalues of an innovation covariance below this are treated as exactly zero.
S_FLOOR = 1e-200


def inv_psd(S: Array) -> Array:
    """Inverse of a PSD innovation covariance, with directions below :data:`S_FLOOR` treated as zero.

    With ``R_v = 0`` the covariance of a converged filter decays to denormals and ``0/0`` would
    give NaN; in a null direction there is nothing left to correct, so the gain is zero there.
    A relative cut-off (``pinv``) does not help: it still inverts a 1x1 denormal.
    """
    if S.shape == (1, 1):  # one output per link: the same value as below, without an eigh call
        s = float(S[0, 0])
        return np.array([[1.0 / s]]) if s > S_FLOOR else np.zeros((1, 1))
    lam, vec = np.linalg.eigh(0.5 * (S + S.T))
    keep = lam > S_FLOOR
    return (vec[:, keep] / lam[keep]) @ vec[:, keep].T


class KalmanPredictor:
    """Standard one-step-ahead Kalman predictor ``x(k+1|k)`` for ``x+ = A x + B u + w``, ``y = C x + v``.

    Used as the centralized filter of C-MPC, and as the reference the DKF must equal when
    the couplings are zero.
    """

    def __init__(
        self,
        A: Array,
        B: Array,
        C: Array,
        Q_w: Array,
        R_v: Array,
        x0: Array,
        Sigma0: Array,
        model_error: WholeSpread | None = None,
        confidence: float = DEFAULT_CONFIDENCE,
    ) -> None:
        """``model_error``: the whole system's vertex differences; with it the filter also carries ``Pi``
        and designs its gains on ``Sigma + Pi / chi2_n(c)``, as :class:`DistributedKalmanFilter` does."""
        n = A.shape[0]
        for name, m, shape in (
            ("B", B, (n, B.shape[1])),
            ("C", C, (C.shape[0], n)),
            ("Q_w", Q_w, (n, n)),
            ("R_v", R_v, (C.shape[0],) * 2),
            ("x0", x0, (n,)),
            ("Sigma0", Sigma0, (n, n)),
        ):
            if np.shape(m) != shape:
                raise ConfigError(f"KalmanPredictor.{name}: expected shape {shape}, got {np.shape(m)}")
        self.A, self.B, self.C, self.Q_w, self.R_v = A, B, C, Q_w, R_v
        self.x_prior = np.array(x0, dtype=float)
        self.sigma = np.array(Sigma0, dtype=float)
        self.model_error = model_error if model_error is not None and model_error.any else None
        self.pi = np.zeros_like(self.sigma)
        self.chi2_n = chi2_quantile(confidence, n)

    def innovation(self, y: Array) -> Array:
        return y - self.C @ self.x_prior

    def filtered(self, y: Array) -> Array:
        if has_pi(self.pi):
            return filtered_sets(self.x_prior, self.sigma, self.pi, self.innovation(y), self.C, self.R_v, self.chi2_n)[
                0
            ]
        return filtered(self.x_prior, self.sigma, self.innovation(y), self.C, self.R_v)

    def gain(self) -> Array:
        """Predictor gain ``L = A Sigma C' (R + C Sigma C')^-1`` (eq. 33)."""
        S = self.R_v + self.C @ self.sigma @ self.C.T
        return self.A @ self.sigma @ self.C.T @ inv_psd(S)

    def restart_from(self, y: Array, unmeasured_var: float) -> None:
        """Restart the prior from the measurement ``y`` alone (an agent that rejoins a run).

        The prior becomes ``x(k|k-1) = C' (C C')^-1 y`` (the measured part; zero in the directions
        ``C`` does not see, e.g. the chain's rate) with covariance ``C' R_v C`` on the measured
        directions and ``unmeasured_var`` on the others; the filter's own recursion then takes over.
        """
        C = self.C
        x = C.T @ np.linalg.solve(C @ C.T, np.asarray(y, dtype=float))
        P = C.T @ np.linalg.solve(C @ C.T, C)  # projector on the measured direction
        self.x_prior = x
        self.sigma = P @ (C.T @ self.R_v @ C) @ P + unmeasured_var * (np.eye(P.shape[0]) - P)

    def update(self, y: Array, u: Array) -> None:
        """Advance ``(x(k|k-1), Sigma(k|k-1))`` to ``k+1`` with measurement ``y(k)`` and input ``u(k)``."""
        e = self.innovation(y)
        A, C, S = self.A, self.C, self.sigma
        if self.model_error is not None:  # the DKF's Pi step (DistributedKalmanFilter._model_error_step), whole
            x_f, s_f, p_f, G = filtered_sets(self.x_prior, S, self.pi, e, C, self.R_v, self.chi2_n)
            L = A @ G
            Phi = A - L @ C
            shapes = [Phi @ self.pi @ Phi.T]
            shapes += self.model_error.disturbance_shapes(
                x_f, np.asarray(u, dtype=float), radius(self.chi2_n, [s_f], [p_f])
            )
            self.pi = minkowski_outer(shapes)
        else:
            L = self.gain()
        self.x_prior = A @ self.x_prior + self.B @ u + L @ e
        # Joseph-like expanded form (same terms as eq. 30), kept symmetric.
        LC = L @ C
        nxt = A @ S @ A.T + self.Q_w + LC @ S @ LC.T + L @ self.R_v @ L.T - (LC @ S @ A.T + A @ S @ LC.T)
        self.sigma = 0.5 * (nxt + nxt.T)


class DistributedKalmanFilter:
    """Agent ``i``'s filter of eq. 28-34.

    Parameters
    ----------
    model : AgentModel
        Nominal per-agent model (``alpha_i = 0``); ``model.D`` holds one block per neighbour.
    Q_w, R_v : ndarray
        Own process ``(n_x, n_x)`` and measurement ``(n_y, n_y)`` noise covariances.
    R_v_neighbours : tuple of ndarray
        Each neighbour's measurement covariance, in neighbour order (the consistent form and the
        neighbour measurement update need it).
    C_neighbours : tuple of ndarray, optional
        Each neighbour's output matrix ``C_j``, in neighbour order (eq. 34); default: this
        agent's own ``C`` for every neighbour (the chain, where every link measures the same).
    x0, Sigma0 : ndarray
        Initial prior.
    form : {"consistent", "paper"}
        Which covariance recursion (module docstring).
    """

    def __init__(
        self,
        model: AgentModel,
        Q_w: Array,
        R_v: Array,
        R_v_neighbours: tuple[Array, ...],
        x0: Array,
        Sigma0: Array,
        form: str = "consistent",
        C_neighbours: tuple[Array, ...] | None = None,
        vertices: tuple[AgentModel, ...] = (),
        confidence: float = DEFAULT_CONFIDENCE,
    ) -> None:
        if form not in COV_FORMS:
            raise ConfigError(f"estimator.form: expected one of {list(COV_FORMS)}, got {form!r}")
        if len(R_v_neighbours) != len(model.neighbours):
            raise ConfigError(
                f"DistributedKalmanFilter.R_v_neighbours: expected {len(model.neighbours)} entries, "
                f"got {len(R_v_neighbours)}"
            )
        self.model = model
        self.form = form
        self.own = KalmanPredictor(model.A, model.B, model.C, Q_w, R_v, x0, Sigma0)
        self.A_ij = tuple(model.D_block(b) for b in range(len(model.neighbours)))
        if C_neighbours is None:
            C_neighbours = tuple(model.C for _ in model.neighbours)
        if len(C_neighbours) != len(model.neighbours):
            raise ConfigError(
                f"DistributedKalmanFilter.C_neighbours: expected {len(model.neighbours)} entries, "
                f"got {len(C_neighbours)}"
            )
        self.C_neighbours = tuple(np.asarray(C, dtype=float) for C in C_neighbours)
        # eq. 34: L_ij = A_ij C_j' (C_j C_j')^-1
        self.L_ij = tuple(Aij @ (Cj.T @ np.linalg.inv(Cj @ Cj.T)) for Aij, Cj in zip(self.A_ij, self.C_neighbours))
        self.R_v_neighbours = R_v_neighbours
        # Fixed per neighbour in the consistent form: (A_ij - L_ij C_j) and L_ij R_j L_ij'.
        self._res = tuple(Aij - Lij @ Cj for Aij, Lij, Cj in zip(self.A_ij, self.L_ij, self.C_neighbours))
        self._LRL = tuple(Lij @ Rj @ Lij.T for Lij, Rj in zip(self.L_ij, R_v_neighbours))
        self._res_zero = tuple(not r.any() for r in self._res)  # the chain's: the neighbour's error cancels
        # _model_error_step in Python floats (_model_error_step_2x1): two states, one output, the consistent
        # form, every neighbour's error cancelled (the chain's links)
        self._fast2 = (
            model.A.shape == (2, 2) and model.C.shape == (1, 2) and form == "consistent" and all(self._res_zero)
        )
        self._LRL_sum = sum(self._LRL, np.zeros((2, 2))) if self._fast2 else None
        # What depends on the covariances alone, by their bits: the gain and the next covariance
        # (update), and per filter (own: None, neighbour b: b) Sigma C', the inverse innovation covariance
        # and the filtered covariance (_covariance_terms).
        self._riccati: dict[tuple, tuple[Array, Array]] = {}
        self._pairs: dict[int | None, dict[bytes, tuple[Array, Array, Array]]] = {}
        # The model-error bound (module docstring): the vertices' differences, Pi(k|k-1) (zero at the known
        # x(0)) and the quantiles of the own (n) and stacked neighbours' (p) errors at the confidence c.
        self.spread = ModelSpread(model, vertices) if vertices else None
        self.pi = np.zeros_like(self.own.sigma)
        if not 0.0 < confidence < 1.0:
            raise ConfigError(f"DistributedKalmanFilter.confidence: expected a value in (0, 1), got {confidence!r}")
        self.chi2_n = chi2_quantile(confidence, model.A.shape[0])
        self.chi2_p = chi2_quantile(confidence, model.D.shape[1])
        #: each neighbour's own chi2_n (its gain's design, which this agent repeats for its z_j(k|k))
        self.chi2_neighbours = tuple(chi2_quantile(confidence, d) for d in model.neighbour_dims)
        #: this tick's update of the own filter and of each neighbour's, by the objects they came from:
        #: :meth:`update` reuses what :meth:`filtered_sets` computed earlier in the tick
        self._memo: dict[int | None, tuple[tuple, tuple[Array, Array, Array, Array]]] = {}

    @property
    def uncertain(self) -> bool:
        """Whether the model error is bounded (vertices given that differ from the nominal model)."""
        return self.spread is not None and self.spread.any

    # -- what this agent publishes / uses -------------------------------------------------
    @property
    def x_prior(self) -> Array:
        return self.own.x_prior

    @property
    def sigma(self) -> Array:
        return self.own.sigma

    def innovation(self, y: Array) -> Array:
        return self.own.innovation(y)

    def filtered(self, y: Array) -> Array:
        """Own ``x_i(k|k)``."""
        return self.own.filtered(y) if not has_pi(self.pi) else self.filtered_sets(y)[0]

    def neighbour_filtered(self, b: int, nb: NeighbourEstimate) -> Array:
        """Neighbour ``b``'s (position in neighbour order) ``x_j(k|k)`` from what it sent."""
        return filtered(nb.x_prior, nb.sigma, nb.innovation, self.C_neighbours[b], self.R_v_neighbours[b])

    def filtered_pair(self, y: Array) -> tuple[Array, Array]:
        """``(filtered(y), filtered_cov())`` at once (:func:`_covariance_terms`)."""
        own = self.own
        return self._pair(None, own.x_prior, own.sigma, own.innovation(y), own.C, own.R_v)

    def neighbour_filtered_pair(self, b: int, nb: NeighbourEstimate) -> tuple[Array, Array]:
        """``(neighbour_filtered(b, nb), neighbour_filtered_cov(b, nb))`` at once (:func:`_covariance_terms`)."""
        return self._pair(b, nb.x_prior, nb.sigma, nb.innovation, self.C_neighbours[b], self.R_v_neighbours[b])

    def _pair(
        self, who: int | None, x_prior: Array, sigma: Array, innovation: Array, C: Array, R_v: Array
    ) -> tuple[Array, Array]:
        """The filtered estimate and covariance, :func:`_covariance_terms` kept by ``sigma``'s bits (the same
        values)."""
        sigma = np.asarray(sigma, dtype=float)
        kept = self._pairs.setdefault(who, {})
        key = sigma.tobytes() + bytes(str(sigma.shape), "ascii")
        hit = kept.get(key)
        if hit is None:
            if len(kept) >= COV_PATTERNS_KEPT:
                kept.clear()
            hit = kept[key] = _frozen(*_covariance_terms(sigma, C, R_v))
        G, S_inv, cov = hit
        return x_prior + G @ (S_inv @ innovation), cov

    def filtered_sets(self, y: Array) -> tuple[Array, Array, Array]:
        """Own ``(x_i(k|k), Sigma_i(k|k), Pi_i(k|k))``: the estimate, its noise error's covariance and its
        model-error shape (zeros without model error, the estimate and covariance then :meth:`filtered_pair`'s)."""
        own = self.own
        if not has_pi(self.pi):
            x, cov = self.filtered_pair(y)
            return x, cov, self.pi
        return self._sets(
            None,
            (y, own.x_prior, own.sigma, self.pi),
            own.x_prior,
            own.sigma,
            self.pi,
            lambda: own.innovation(y),
            own.C,
            own.R_v,
            self.chi2_n,
        )[:3]

    def neighbour_filtered_sets(self, b: int, nb: NeighbourEstimate) -> tuple[Array, Array, Array]:
        """Neighbour ``b``'s ``(x_j(k|k), Sigma_j(k|k), Pi_j(k|k))`` from what it sent (:meth:`filtered_sets`)."""
        if not has_pi(nb.pi):
            x, cov = self.neighbour_filtered_pair(b, nb)
            return x, cov, np.zeros_like(cov)
        C, R = self.C_neighbours[b], self.R_v_neighbours[b]
        return self._sets(
            b,
            (nb,),
            nb.x_prior,
            np.asarray(nb.sigma, dtype=float),
            np.asarray(nb.pi, dtype=float),
            nb.innovation,
            C,
            R,
            self.chi2_neighbours[b],
        )[:3]

    def _sets(
        self,
        who: int | None,
        key: tuple,
        x_prior: Array,
        sigma: Array,
        pi: Array,
        innovation: Array | Callable[[], Array],
        C: Array,
        R_v: Array,
        chi2: float,
    ) -> tuple[Array, Array, Array, Array]:
        """:func:`filtered_sets`, kept for the tick by the identity of what it came from; ``innovation`` may be a
        function that computes it, called only when nothing is kept (the filter's and the controller's calls of a
        tick share one)."""
        hit = self._memo.get(who)
        if hit is not None and len(hit[0]) == len(key) and all(a is b for a, b in zip(hit[0], key)):
            return hit[1]
        if callable(innovation):
            innovation = innovation()
        out = filtered_sets(x_prior, sigma, pi, innovation, C, R_v, chi2)
        self._memo[who] = (key, out)
        return out

    def filtered_cov(self) -> Array:
        """Covariance of own ``x_i(k|k)``'s error."""
        return filtered_cov(self.own.sigma, self.own.C, self.own.R_v)

    def neighbour_filtered_cov(self, b: int, nb: NeighbourEstimate) -> Array:
        """Covariance of the error of neighbour ``b``'s ``x_j(k|k)`` as computed from what it sent."""
        return filtered_cov(nb.sigma, self.C_neighbours[b], self.R_v_neighbours[b])

    # -- eq. 28 and 30 ---------------------------------------------------------------------
    def update(self, y: Array, u: Array, neighbours: tuple[NeighbourEstimate, ...]) -> None:
        """Advance the prior to ``k+1`` with ``y_i(k)``, ``u_i(k)`` and the neighbours' tick-``k`` data
        (and ``Pi_i`` with it, when the model error is bounded: :meth:`_model_error_step`)."""
        if len(neighbours) != len(self.A_ij):
            raise ValueError(
                f"DistributedKalmanFilter.update: expected {len(self.A_ij)} neighbour estimates, got {len(neighbours)}"
            )
        own = self.own
        e = own.innovation(y)
        if self.uncertain:
            L, sigma_next, pi_next = self._model_error_step(y, np.asarray(u, dtype=float), neighbours)
            self.pi = pi_next
        else:
            L, sigma_next = self._covariance_step(neighbours)
        x_next = own.A @ own.x_prior + own.B @ u + L @ e
        for Aij, Lij, nb in zip(self.A_ij, self.L_ij, neighbours):
            x_next = x_next + Aij @ nb.x_prior + Lij @ nb.innovation
        own.x_prior = x_next
        own.sigma = sigma_next
        self._memo.clear()

    def _model_error_step(
        self, y: Array, u: Array, neighbours: tuple[NeighbourEstimate, ...]
    ) -> tuple[Array, Array, Array]:
        """``(L_ii, Sigma_i(k+1|k), Pi_i(k+1|k))`` with the model error bounded (``docs/modelling.md``).

        The prior error splits as ``e = e_s + e_d``; with any gains::

            e_s+ = (A - L C) e_s + sum_j (A_ij - L_ij C_j) e_s,j + w - L v - sum_j L_ij v_j
            e_d+ = (A - L C) e_d + sum_j (A_ij - L_ij C_j) e_d,j + d,   d = sum_l lambda_l delta_l

        ``Sigma`` by eq. 30 at ``L`` (designed on ``Sigma_g``), ``Pi`` the outer ellipsoid of the Minkowski
        sum of the images of ``Ell(Pi)``, each ``Ell(Pi_j)`` and the sets holding ``d``, the vertex
        differences evaluated at ``x(k|k)``, ``u`` and ``z(k|k)`` with their errors' radii at confidence c.
        """
        own = self.own
        x_f, s_f, p_f, G = self._own_sets(y)
        L = own.A @ G
        sets = [self.neighbour_filtered_sets(b, nb) for b, nb in enumerate(neighbours)]
        z_f = np.concatenate([z for z, _, _ in sets]) if sets else np.zeros(0)
        r_x = radius(self.chi2_n, [s_f], [p_f])
        r_z = radius(self.chi2_p, [c for _, c, _ in sets], [p for _, _, p in sets])
        if self._fast2:
            return (
                L,
                *_model_error_step_2x1(
                    own.A,
                    G,
                    own.C,
                    own.sigma,
                    self.pi,
                    own.Q_w,
                    float(own.R_v[0, 0]),
                    self._LRL_sum,
                    self.spread.deltas(x_f, u, z_f),
                    self.spread.spread_x * r_x + self.spread.spread_z * r_z,
                ),
            )
        Phi = own.A - L @ own.C
        shapes = [Phi @ self.pi @ Phi.T]
        for res, nb, zero in zip(self._res, neighbours, self._res_zero):
            if not zero and has_pi(nb.pi):
                shapes.append(res @ np.asarray(nb.pi, dtype=float) @ res.T)
        shapes += self.spread.disturbance_shapes(x_f, u, z_f, r_x, r_z)
        # Sigma(k+1|k) of eq. 30 at L, in the factored form (A - LC) S (A - LC)' + Q + L R L' (the same value)
        nxt = Phi @ own.sigma @ Phi.T + own.Q_w + L @ own.R_v @ L.T
        for Aij, res, LRL, nb, zero in zip(self.A_ij, self._res, self._LRL, neighbours, self._res_zero):
            if self.form == "paper":
                nxt = nxt + Aij @ nb.sigma @ Aij.T
            else:
                nxt = nxt + LRL if zero else nxt + res @ nb.sigma @ res.T + LRL
        return L, 0.5 * (nxt + nxt.T), minkowski_outer(shapes)

    def _own_sets(self, y: Array) -> tuple[Array, Array, Array, Array]:
        """:meth:`filtered_sets` with the measurement update's gain ``G`` (``L_ii = A G``)."""
        own = self.own
        if has_pi(self.pi):
            return self._sets(
                None,
                (y, own.x_prior, own.sigma, self.pi),
                own.x_prior,
                own.sigma,
                self.pi,
                lambda: own.innovation(y),
                own.C,
                own.R_v,
                self.chi2_n,
            )
        SC, S_inv, cov = _covariance_terms(own.sigma, own.C, own.R_v)
        G = SC @ S_inv
        return own.x_prior + G @ own.innovation(y), cov, self.pi, G

    def _covariance_step(self, neighbours: tuple[NeighbourEstimate, ...]) -> tuple[Array, Array]:
        """``(L_ii, Sigma_i(k+1|k))`` (eq. 33, 30): functions of the covariances alone, kept by their bits."""
        own = self.own
        S = own.sigma
        key = (S.tobytes(), *((np.shape(nb.sigma), np.asarray(nb.sigma, dtype=float).tobytes()) for nb in neighbours))
        hit = self._riccati.get(key)
        if hit is not None:
            return hit
        L = own.gain()
        nxt = self._sigma_next(L, neighbours)
        if len(self._riccati) >= COV_PATTERNS_KEPT:
            self._riccati.clear()
        hit = self._riccati[key] = _frozen(L, nxt)
        return hit

    def _sigma_next(self, L: Array, neighbours: tuple[NeighbourEstimate, ...]) -> Array:
        """``Sigma_i(k+1|k)`` of eq. 30 at the gain ``L`` (the expanded Joseph form holds for any gain)."""
        own = self.own
        S, A, C = own.sigma, own.A, own.C
        LC = L @ C
        nxt = A @ S @ A.T + own.Q_w + LC @ S @ LC.T + L @ own.R_v @ L.T - (LC @ S @ A.T + A @ S @ LC.T)
        for Aij, res, LRL, nb in zip(self.A_ij, self._res, self._LRL, neighbours):
            if self.form == "paper":
                nxt = nxt + Aij @ nb.sigma @ Aij.T
            else:
                nxt = nxt + res @ nb.sigma @ res.T + LRL
        return 0.5 * (nxt + nxt.T)
