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

from dataclasses import dataclass

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array, ConfigError
from . import dkf2x1 as f2
from .base import any_nonzero
from .dkf2x1 import S_FLOOR
from .modelerror import (
    DEFAULT_CONFIDENCE,
    ModelSpread,
    WholeSpread,
    chi2_quantile,
    lambda_max,
    lambda_max_2x2,
    minkowski_outer,
    radius,
    radius_of,
)

COV_FORMS = ("paper", "consistent")
#: Covariance patterns each of the filter's caches keeps: its covariances depend on no measurement and
#: converge, to a cycle of a few bit patterns (docs/performance.md, "The control step"); a few more cost nothing.
COV_PATTERNS_KEPT = 4
#: ``(x(k|k), Sigma(k|k), Pi(k|k), G)`` of a measurement update (:func:`filtered_sets`)
_Sets = tuple[Array, Array, Array, Array]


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


def _update_consts(n: int, C: Array, R_v: Array, chi2: float) -> tuple[float, float, float, float] | None:
    """``(c1, c2, r, 1 / chi2)`` of a filter of two states and one output (:func:`filtered_sets`' float path,
    :mod:`~rdlmpc.agents.dkf2x1`); None for any other."""
    if n != 2 or np.shape(C) != (1, 2) or np.shape(R_v) != (1, 1) or not chi2 > 0.0:
        return None
    c1, c2 = np.asarray(C, dtype=float)[0].tolist()
    return c1, c2, float(R_v[0, 0]), 1.0 / chi2


def _one_each(u: Array, e: Array, neighbours: tuple[NeighbourEstimate, ...]) -> bool:
    """Whether the input, the innovation and each neighbour's innovation have one entry each (as numpy arrays)."""
    return (
        u.shape == (1,) and e.shape == (1,) and all(getattr(nb.innovation, "shape", None) == (1,) for nb in neighbours)
    )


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
    if sigma.shape == (2, 2) and C.shape == (1, 2):  # in Python floats (:mod:`~rdlmpc.agents.dkf2x1`)
        c1, c2 = C[0].tolist()
        x1, x2 = x_prior.tolist()
        return f2.filtered_sets(
            (x1, x2), f2.sym(sigma), f2.sym(pi), float(innovation[0]), c1, c2, float(R_v[0, 0]), 1.0 / chi2
        )[0]
    Sg = sigma + pi * (1.0 / chi2)
    SC = Sg @ C.T
    G = SC @ inv_psd(C @ SC + R_v)
    IGC = _eye(sigma.shape[0]) - G @ C
    s_f = IGC @ sigma @ IGC.T + G @ R_v @ G.T
    p_f = IGC @ pi @ IGC.T
    return x_prior + G @ innovation, 0.5 * (s_f + s_f.T), 0.5 * (p_f + p_f.T), G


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
        #: the last innovation, by the objects it came from: a tick asks it of the same ``y`` and prior up to
        #: three times (the estimate sent, the filtered sets, the prediction)
        self._innovation: tuple[Array | None, Array | None, Array | None] = (None, None, None)

    def innovation(self, y: Array) -> Array:
        y_, x_, e = self._innovation
        if y is y_ and self.x_prior is x_:
            return e
        e = y - self.C @ self.x_prior
        e.flags.writeable = False  # handed out again (the Estimate's, the filter's): it must not change
        self._innovation = (y, self.x_prior, e)
        return e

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
        # _model_error_step in Python floats (dkf2x1.model_error_step): two states, one output, the consistent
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
        #: the vertices' input columns as floats, for one input (dkf2x1.deltas)
        self._dB2 = self.spread.dB[:, :, 0].tolist() if self.spread is not None and model.B.shape[1] == 1 else None
        self.pi = np.zeros_like(self.own.sigma)
        if not 0.0 < confidence < 1.0:
            raise ConfigError(f"DistributedKalmanFilter.confidence: expected a value in (0, 1), got {confidence!r}")
        self.chi2_n = chi2_quantile(confidence, model.A.shape[0])
        self.chi2_p = chi2_quantile(confidence, model.D.shape[1])
        #: each neighbour's own chi2_n (its gain's design, which this agent repeats for its z_j(k|k))
        self.chi2_neighbours = tuple(chi2_quantile(confidence, d) for d in model.neighbour_dims)
        # The Python-float path's constants (agents/dkf2x1.py): the measurement update's, own and per neighbour
        # (None: not two states and one output), and the model-error step's (_fast2)
        self._own2 = _update_consts(model.A.shape[0], model.C, R_v, self.chi2_n)
        self._nb2 = tuple(
            _update_consts(d, C, R, chi2)
            for d, C, R, chi2 in zip(model.neighbour_dims, self.C_neighbours, R_v_neighbours, self.chi2_neighbours)
        )
        if self._fast2:
            self._A2 = tuple(model.A.ravel().tolist())
            self._C2 = tuple(model.C[0].tolist())
            self._Q2, self._LRL2, self._r2 = f2.sym(Q_w), f2.sym(self._LRL_sum), float(R_v[0, 0])
        # eq. 28's prediction in floats (dkf2x1.predict): one input, every neighbour with one output
        self._predict2 = (
            (tuple(model.B[:, 0].tolist()), tuple(tuple(L[:, 0].tolist()) for L in self.L_ij))
            if model.A.shape == (2, 2)
            and model.B.shape == (2, 1)
            and model.C.shape == (1, 2)
            and all(L.shape == (2, 1) for L in self.L_ij)
            else None
        )
        #: the floats of the own covariance and model-error shape the float path made, with the arrays they are
        #: of (used while those are the filter's: anything that replaces the arrays makes them unpack again)
        self._sig2: tuple[Array, f2.Sym] | None = None
        self._pi2: tuple[Array, f2.Sym] | None = None
        #: this tick's update of the own filter and of each neighbour's, by the objects they came from:
        #: :meth:`update` reuses what :meth:`filtered_sets` computed earlier in the tick
        self._memo: dict[int | None, tuple[tuple, _Sets, tuple | None]] = {}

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
        if not self._has_pi():
            x, cov = self.filtered_pair(y)
            return x, cov, self.pi
        return self._own_sets_f(y)[0][:3]

    def neighbour_filtered_sets(self, b: int, nb: NeighbourEstimate) -> tuple[Array, Array, Array]:
        """Neighbour ``b``'s ``(x_j(k|k), Sigma_j(k|k), Pi_j(k|k))`` from what it sent (:meth:`filtered_sets`)."""
        return self._neighbour_sets_f(b, nb)[0][:3]

    def _has_pi(self) -> bool:
        """:func:`has_pi` of the own model-error shape (by its floats when the float path made it)."""
        kept = self._pi2
        if kept is not None and kept[0] is self.pi:
            p11, p12, p22 = kept[1]
            return bool(p11 or p12 or p22)  # symmetric, as made; NaN counts, as in any_nonzero
        return has_pi(self.pi)

    def _sym(self, S: Array, kept: tuple[Array, f2.Sym] | None) -> f2.Sym:
        """The upper triangle of the filter's own 2 x 2 ``S``, from ``kept`` when it is of ``S``."""
        return kept[1] if kept is not None and kept[0] is S else f2.sym(S)

    def _own_sets_f(self, y: Array) -> tuple[_Sets, tuple | None]:
        """:func:`filtered_sets` of the own filter with its model-error shape, kept for the tick by the identity of
        what it came from (the filter's and the controller's calls of a tick share one), and the floats of the
        float path (:func:`rdlmpc.agents.dkf2x1.filtered_sets`; None: the numpy path)."""
        own = self.own
        key = (y, own.x_prior, own.sigma, self.pi)
        hit = self._memo.get(None)
        if hit is not None and all(a is b for a, b in zip(hit[0], key)):
            return hit[1], hit[2]
        e = own.innovation(y)
        if self._own2 is not None:
            c1, c2, r, k = self._own2
            x1, x2 = own.x_prior.tolist()
            s, p = self._sym(own.sigma, self._sig2), self._sym(self.pi, self._pi2)
            out, floats = f2.filtered_sets((x1, x2), s, p, float(e[0]), c1, c2, r, k)
        else:
            out, floats = filtered_sets(own.x_prior, own.sigma, self.pi, e, own.C, own.R_v, self.chi2_n), None
        self._memo[None] = (key, out, floats)
        return out, floats

    def _neighbour_sets_f(
        self, b: int, nb: NeighbourEstimate
    ) -> tuple[tuple[Array, Array, Array, Array], tuple | None]:
        """Neighbour ``b``'s filtered sets (the gain last: None without a model-error shape) as
        :meth:`_own_sets_f` gives the own, kept for the tick by the estimate's identity."""
        hit = self._memo.get(b)
        if hit is not None and hit[0][0] is nb:
            return hit[1], hit[2]
        sigma = np.asarray(nb.sigma, dtype=float)
        consts = self._nb2[b]
        if nb.pi is None:
            pi = None
        elif consts is not None and sigma.shape == (2, 2) and np.shape(nb.pi) == (2, 2):
            pi = np.asarray(nb.pi, dtype=float)
            (p11, p12), (p21, p22) = pi.tolist()
            if p11 or p12 or p21 or p22:  # has_pi, by the floats (NaN counts)
                c1, c2, r, k = consts
                x1, x2 = nb.x_prior.tolist()
                s = f2.sym(sigma)
                out, floats = f2.filtered_sets((x1, x2), s, (p11, p12, p22), float(nb.innovation[0]), c1, c2, r, k)
                self._memo[b] = ((nb,), out, floats)
                return out, floats
            pi = None
        elif has_pi(nb.pi):
            pi = np.asarray(nb.pi, dtype=float)
            C, R = self.C_neighbours[b], self.R_v_neighbours[b]
            out = filtered_sets(nb.x_prior, sigma, pi, nb.innovation, C, R, self.chi2_neighbours[b])
            self._memo[b] = ((nb,), out, None)
            return out, None
        else:
            pi = None
        x, cov = self.neighbour_filtered_pair(b, nb)
        return (x, cov, np.zeros_like(cov), None), None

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
        u_ = np.asarray(u, dtype=float)
        if self.uncertain:
            L, sigma_next, pi_next = self._model_error_step(y, u_, neighbours)
            self.pi = pi_next
        else:
            L, sigma_next = self._covariance_step(neighbours)
        if self._predict2 is not None and _one_each(u_, e, neighbours):
            B, L_ij = self._predict2
            x_next = f2.predict(own.A, own.x_prior, B, float(u_[0]), L, float(e[0]), self.A_ij, L_ij, neighbours)
        else:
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
        (x_f, s_f, p_f, G), own_f = self._own_sets_f(y) if self._has_pi() else (self._own_sets_zero(y), None)
        L = own.A @ G
        sets = [self._neighbour_sets_f(b, nb) for b, nb in enumerate(neighbours)]
        z_f = np.concatenate([o[0] for o, _ in sets]) if sets else np.zeros(0)
        # radius() from the largest eigenvalues, by the floats where the float path made them (the same values)
        if own_f is not None:
            r_x = radius_of(self.chi2_n, [lambda_max_2x2(*own_f[2])], [lambda_max_2x2(*own_f[3])])
        else:
            r_x = radius(self.chi2_n, [s_f], [p_f])
        r_z = (
            radius_of(
                self.chi2_p,
                [lambda_max(o[1]) if f is None else lambda_max_2x2(*f[2]) for o, f in sets],
                [lambda_max(o[2]) if f is None else lambda_max_2x2(*f[3]) for o, f in sets],
            )
            if sets
            else 0.0
        )
        if self._fast2:
            G1, G2 = own_f[:2] if own_f is not None else G[:, 0].tolist()
            (sigma_next, pi_next), (s2, p2) = f2.model_error_step(
                self._A2,
                G1,
                G2,
                self._C2,
                self._sym(own.sigma, self._sig2),
                self._sym(self.pi, self._pi2),
                self._Q2,
                self._r2,
                self._LRL2,
                f2.deltas(self.spread.dA, self._dB2, self.spread.dD, x_f, float(u[0]), z_f)
                if self._dB2 is not None and u.shape == (1,)
                else self.spread.deltas(x_f, u, z_f).tolist(),
                self.spread.spread_x * r_x + self.spread.spread_z * r_z,
            )
            self._sig2, self._pi2 = (sigma_next, s2), (pi_next, p2)
            return L, sigma_next, pi_next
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

    def _own_sets_zero(self, y: Array) -> tuple[Array, Array, Array, Array]:
        """:meth:`filtered_sets` with the measurement update's gain ``G`` (``L_ii = A G``), without a model-error
        shape."""
        own = self.own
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
