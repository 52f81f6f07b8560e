"""L1 adaptive controller for one link (Hovakimyan & Cao, piecewise-constant adaptation law).

The baseline of the paper's comparison (math notes, section 5). Each agent sees only its own
state estimate ``x_i(k|k)``; everything else is uncertainty the adaptive law must absorb.
Written about the nominal link ``A = A_ii(0)``, ``B = B_i``, the true link is::

    x' = A_m x + B (u_ad + sigma_m(t)) + B_um sigma_um(t),     u = -k_m' x + u_ad,
    A_m = A - B k_m',   B_um = [1, 0]'

* ``sigma_m``  (matched, along ``B``): the coupling ``sum_j A_ij x_j``, which enters the rate row;
* ``sigma_um`` (unmatched, along ``B_um``): ``delta_i alpha_i(t) x_2``, which enters the angle row.

``Bbar = [B, B_um]`` is square and invertible, so ``sigma = [sigma_m, sigma_um]`` is any
disturbance on the link. At sample ``Ts`` (Hovakimyan & Cao 2010, piecewise-constant law):

* predictor  ``x_pred(k+1) = Phi_m x_pred(k) + Gamma_b (u_ad(k) + sigma_hat_m(k)) + Gamma_um sigma_hat_um(k)``
  with ``Phi_m = e^{A_m Ts}``, ``Gamma_b = Phi(Ts) B``, ``Gamma_um = Phi(Ts) B_um`` and
  ``Phi(Ts) = int_0^Ts e^{A_m s} ds`` (``= A_m^{-1}(e^{A_m Ts} - I)`` when ``A_m`` is invertible);
* adaptation ``sigma_hat(k) = -Bbar^{-1} Phi(Ts)^{-1} e^{A_m Ts} x_tilde(k)``, ``x_tilde = x_pred - x``.
  It picks the piecewise-constant estimate that would bring ``x_tilde`` to zero at the next
  sample if ``sigma`` were zero, so for a constant ``sigma`` it settles one sample late, at
  ``sigma_hat = Bbar^{-1} e^{A_m Ts} Bbar sigma`` with ``x_tilde = -Phi(Ts) Bbar sigma``: both
  ``O(Ts)`` away from exact, and exact as ``Ts -> 0``;
* control ``u_ad = -C(z) [sigma_hat_m + H_m(0)^{-1} H_um(0) sigma_hat_um]``, ``C(s) = omega_c / (s + omega_c)``
  discretised exactly (step invariant, ``a = e^{-omega_c Ts}``) and read after its update,
  ``u_f(k) = a u_f(k-1) + (1 - a) eta(k)``, so this tick's estimate acts at once (the strictly
  causal reading adds one sample of loop delay and ~12 % cost on the paper's chain);
  ``u = sat(-k_m' x + u_ad)``, and the predictor is driven by the ``u_ad`` actually applied
  (``u + k_m' x``) so that saturation is not learnt as a disturbance.

``H_m(s) = c (sI - A_m)^{-1} B`` and ``H_um(s) = c (sI - A_m)^{-1} B_um`` with ``c = [1, 0]``
(the output is the angle). The exact unmatched compensation is the dynamic
``H_m(s)^{-1} H_um(s)``; its DC value is used instead, which removes the unmatched part's
steady-state effect on the angle and leaves only its transient. It can be switched off
(``L1Params.compensate_unmatched``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_continuous_are

from rdlmpc.agents.base import ControlDecision, LocalObservation, saturate
from rdlmpc.plant.model import NX, ChainSpec, ConfigError, zoh

Array = NDArray[np.float64]

B_UM = np.array([[1.0], [0.0]])  #: unmatched direction: the angle row, where ``delta alpha x_2`` acts
C_OUT = np.array([[1.0, 0.0]])  #: the regulated output ``y = angle``


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float, complex, np.number)) and not isinstance(v, bool)


@dataclass(frozen=True)
class L1Params:
    """Design of the per-link L1 controller.

    Defaults and why:

    * ``q_weights = (1, 1)``, ``r_weight = 1``: the reference model ``A_m`` is the
      continuous LQR of the nominal link (``alpha = 0``, no coupling) with the paper's
      weights ``M_i = I``, ``R_i = 1``; for the paper's link ``k_m = [0.677, 1.534]``,
      poles ``-0.77 +- 0.70j`` (damping 0.74), so the ideal closed loop is well damped and
      ``|k_m' x(0)| = 0.07`` is far below ``u_max = 4``.
    * ``omega_c = 10`` rad/s: the coupling (gain up to 2 on the neighbours' angles, which
      makes the chain open-loop unstable at about 1 rad/s) must be cancelled inside the
      filter's bandwidth, so ``omega_c`` is an order above the reference model and the
      chain's unstable mode; it stays below the Nyquist rate ``pi / Ts = 31`` rad/s at
      ``Ts = 0.1`` so the filtered input is still smooth.
    * ``compensate_unmatched = True``: cancel the DC effect of ``0.2 alpha x_2`` on the angle
      (the law as specified). In pure regulation that term vanishes at DC anyway, and
      ``False`` is marginally better there (20 s cost 1.219 vs 1.241 at ``alpha = 0``).

    With these, on the paper's 3-link chain at ``Ts = 0.1`` and constant ``alpha`` in
    ``{-1, 0, 1}``, the whole closed loop (plant, predictors, filters; linear while unsaturated)
    has spectral radius <= 0.951 and every mode damping >= 0.57, and from ``x_i(0) = [0.1, 0]``
    ``|u| < 0.25``.

    Parameters
    ----------
    q_weights : tuple of float
        Diagonal of the LQR state weight (2 entries, >= 0) for ``k_m``.
    r_weight : float
        LQR input weight (> 0).
    poles : tuple of complex or None
        If given, the two closed-loop poles of ``A_m`` (rad/s, negative real parts, real
        or a conjugate pair), placed by Ackermann's formula instead of the LQR.
    omega_c : float
        Bandwidth of the low-pass filter ``C(s) = omega_c / (s + omega_c)`` (rad/s, > 0).
    compensate_unmatched : bool
        Add ``H_m(0)^{-1} H_um(0) sigma_hat_um`` to the filtered input.
    """

    q_weights: tuple[float, float] = (1.0, 1.0)
    r_weight: float = 1.0
    poles: tuple[complex, complex] | None = None
    omega_c: float = 10.0
    compensate_unmatched: bool = True

    def __post_init__(self) -> None:
        q = self.q_weights
        if not isinstance(q, (list, tuple)) or len(q) != NX or not all(_is_number(v) and not isinstance(v, complex) for v in q):
            raise ConfigError(f"l1.q_weights: expected {NX} real numbers, got {q!r}")
        if not all(np.isfinite(q)) or min(q) < 0 or max(q) == 0:
            raise ConfigError(f"l1.q_weights: entries must be finite, >= 0 and not all 0, got {list(q)}")
        object.__setattr__(self, "q_weights", tuple(float(v) for v in q))
        r = self.r_weight
        if not _is_number(r) or isinstance(r, complex) or not np.isfinite(r) or r <= 0:
            raise ConfigError(f"l1.r_weight: LQR input weight must be a finite number > 0, got {r!r}")
        if self.poles is not None:
            p = self.poles
            if not isinstance(p, (list, tuple)) or len(p) != NX or not all(_is_number(v) for v in p):
                raise ConfigError(f"l1.poles: expected {NX} (complex) numbers, got {p!r}")
            pc = np.array(p, dtype=complex)
            if not np.all(np.isfinite(pc)) or np.max(pc.real) >= 0:
                raise ConfigError(f"l1.poles: poles must be finite with negative real parts, got {list(p)}")
            # a real feedback gain needs a self-conjugate pole set
            if not np.allclose(np.sort_complex(pc), np.sort_complex(pc.conj())):
                raise ConfigError(f"l1.poles: poles must be real or a complex-conjugate pair, got {list(p)}")
            object.__setattr__(self, "poles", tuple(complex(v) for v in p))
        w = self.omega_c
        if not _is_number(w) or isinstance(w, complex) or not np.isfinite(w) or w <= 0:
            raise ConfigError(f"l1.omega_c: filter bandwidth must be a finite number > 0 rad/s, got {w!r}")
        if not isinstance(self.compensate_unmatched, bool):
            raise ConfigError(f"l1.compensate_unmatched: expected true or false, got {self.compensate_unmatched!r}")


def _lqr_gain(A: Array, B: Array, Q: Array, R: Array) -> Array:
    """Continuous LQR gain ``k = R^{-1} B' P`` (row vector)."""
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def _ackermann_gain(A: Array, B: Array, poles: tuple[complex, ...]) -> Array:
    """Single-input pole placement ``k = e_n' Ctrb^{-1} p(A)``; handles repeated poles."""
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, j) @ B for j in range(n)])
    coeffs = np.real(np.poly(np.array(poles, dtype=complex)))
    pA = sum(c * np.linalg.matrix_power(A, n - j) for j, c in enumerate(coeffs))
    e_n = np.zeros((1, n))
    e_n[0, -1] = 1.0
    return e_n @ np.linalg.solve(ctrb, pA)


@dataclass(frozen=True)
class L1Design:
    """The matrices of one link's L1 controller (all derived from ``L1Params``).

    Attributes
    ----------
    k_m : ndarray, shape (2,)
        State feedback, ``u = -k_m' x + u_ad``.
    A_m : ndarray, shape (2, 2)
        Reference model ``A - B k_m'``.
    Phi_m, Phi_Ts : ndarray, shape (2, 2)
        ``e^{A_m Ts}`` and ``int_0^Ts e^{A_m s} ds``.
    Gamma_b, Gamma_um : ndarray, shape (2,)
        ``Phi_Ts B`` and ``Phi_Ts B_um``.
    adapt_gain : ndarray, shape (2, 2)
        ``-Bbar^{-1} Phi_Ts^{-1} Phi_m``, so ``sigma_hat = adapt_gain @ x_tilde``.
    um_gain : float
        ``H_m(0)^{-1} H_um(0)`` (0 when the unmatched part is not compensated).
    filter_pole : float
        ``e^{-omega_c Ts}``, the exact discretisation of ``C(s)``.
    """

    k_m: Array
    A_m: Array
    Phi_m: Array
    Phi_Ts: Array
    Gamma_b: Array
    Gamma_um: Array
    adapt_gain: Array
    um_gain: float
    filter_pole: float


def design(spec: ChainSpec, i: int, Ts: float, params: L1Params) -> L1Design:
    """Compute the L1 matrices of link ``i`` at sample time ``Ts``.

    Raises
    ------
    ConfigError
        If ``i`` or ``Ts`` is bad, or the design gives a non-Hurwitz ``A_m``.
    """
    if not isinstance(i, (int, np.integer)) or isinstance(i, bool) or not 0 <= i < spec.n_links:
        raise ConfigError(f"i: link index must be an integer in [0, {spec.n_links}), got {i!r}")
    if not _is_number(Ts) or isinstance(Ts, complex) or not np.isfinite(Ts) or Ts <= 0:
        raise ConfigError(f"Ts: sample time must be a positive finite number, got {Ts!r}")
    A = spec.A_ii(int(i), 0.0)
    B = spec.B_i(int(i))
    if params.poles is None:
        k = _lqr_gain(A, B, np.diag(params.q_weights), np.array([[params.r_weight]]))
    else:
        k = _ackermann_gain(A, B, params.poles)
    A_m = A - B @ k
    if np.max(np.linalg.eigvals(A_m).real) >= 0:
        which = "l1.poles" if params.poles is not None else "l1.q_weights"
        raise ConfigError(f"{which}: the reference model A_m is not Hurwitz (eigenvalues {np.linalg.eigvals(A_m)})")
    # Van Loan's augmented exponential gives e^{A_m Ts} and its integral exactly, singular A_m or not
    Phi_m, Phi_Ts = zoh(A_m, np.eye(NX), float(Ts))
    Bbar = np.hstack([B, B_UM])
    # Phi(Ts) is singular only if A_m has eigenvalues at 2 pi j n / Ts; check before inverting
    if np.linalg.cond(Phi_Ts @ Bbar) > 1e12:
        raise ConfigError(f"Ts: Phi(Ts) Bbar is singular at Ts = {Ts} (a pathological sample time for A_m)")
    adapt_gain = -np.linalg.solve(Phi_Ts @ Bbar, Phi_m)
    if params.compensate_unmatched:
        # DC gains H(0) = -c A_m^{-1} b (A_m is Hurwitz, so invertible)
        H_m0 = float(-(C_OUT @ np.linalg.solve(A_m, B))[0, 0])
        H_um0 = float(-(C_OUT @ np.linalg.solve(A_m, B_UM))[0, 0])
        um_gain = H_um0 / H_m0
    else:
        um_gain = 0.0
    return L1Design(
        k_m=k.ravel(),
        A_m=A_m,
        Phi_m=Phi_m,
        Phi_Ts=Phi_Ts,
        Gamma_b=(Phi_Ts @ B).ravel(),
        Gamma_um=(Phi_Ts @ B_UM).ravel(),
        adapt_gain=adapt_gain,
        um_gain=um_gain,
        filter_pole=float(np.exp(-params.omega_c * Ts)),
    )


class L1AdaptiveController:
    """L1 adaptive controller of link ``i`` (a :class:`~rdlmpc.agents.base.LinkController`).

    Uses only ``obs.x_hat``; the neighbours' states are never read.

    Parameters
    ----------
    spec : ChainSpec
        The chain (for the nominal link and ``u_max``).
    i : int
        Link index.
    Ts : float
        Sample time (s); also the adaptation sample.
    params : L1Params
        Design parameters.
    """

    def __init__(self, spec: ChainSpec, i: int, Ts: float, params: L1Params) -> None:
        if not isinstance(params, L1Params):
            raise ConfigError(f"params: expected L1Params, got {type(params).__name__}")
        self.spec = spec
        self.i = int(i)
        self.Ts = float(Ts)
        self.params = params
        self.design = design(spec, i, Ts, params)
        self.u_max = np.array([spec.u_max[self.i]])
        self.reset()

    def reset(self) -> None:
        """Forget the predictor, the estimate and the filter state."""
        self.x_pred: Array | None = None  # set to the first estimate, so x_tilde(0) = 0
        self.sigma_hat = np.zeros(2)  # [sigma_m, sigma_um]
        self.x_tilde = np.zeros(NX)
        self.u_filt = 0.0  # output of C(z)

    def step(self, obs: LocalObservation) -> ControlDecision:
        """Adapt, filter and return the saturated input for tick ``obs.k``."""
        d = self.design
        x = np.asarray(obs.x_hat, dtype=float).reshape(-1)
        if x.shape != (NX,):
            raise ValueError(f"obs.x_hat: expected shape ({NX},), got {np.shape(obs.x_hat)}")
        if self.x_pred is None:
            self.x_pred = x.copy()
        self.x_tilde = self.x_pred - x
        self.sigma_hat = d.adapt_gain @ self.x_tilde
        eta = self.sigma_hat[0] + d.um_gain * self.sigma_hat[1]
        # exact discretisation of C(s) with eta held over the sample; the output is taken
        # after the update so that this tick's estimate already acts (no extra delay)
        self.u_filt = d.filter_pole * self.u_filt + (1.0 - d.filter_pole) * eta
        u = saturate(np.array([-d.k_m @ x - self.u_filt]), self.u_max)
        # the predictor must see the input actually applied, or saturation would be learnt as sigma
        u_ad = float(u[0] + d.k_m @ x)
        self.x_pred = (
            d.Phi_m @ self.x_pred + d.Gamma_b * (u_ad + self.sigma_hat[0]) + d.Gamma_um * self.sigma_hat[1]
        )
        return ControlDecision(u=u, certificate=None, plan=np.zeros((0, NX)))
