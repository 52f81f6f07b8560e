"""The L1 controller's design, :class:`L1Params`: the ``[l1]`` table of the configuration.

Owned by the controller (:mod:`~rdlmpc.agents.l1`), kept apart from it so that the
configuration checks these values without importing the controller's design maths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..plant.validate import ConfigError


def is_number(v: object) -> bool:
    return isinstance(v, (int, float, complex, np.number)) and not isinstance(v, bool)


@dataclass(frozen=True)
class L1Params:
    """Design of the per-agent L1 controller.

    Defaults and why:

    * ``q_weights = None``, ``r_weight = None``: the reference model ``A_m`` is the LQR of
      the nominal agent (the polytope's centre, no coupling) with the agent's own cost
      weights ``M_i``, ``R_i`` (eq. 14). For the paper's chain these are ``I`` and ``1``, and
      for its link ``k_m = [0.677, 1.534]``, poles ``-0.77 +- 0.70j`` (damping 0.74), so the
      ideal closed loop is well damped and ``|k_m x(0)| = 0.07`` is far below ``u_max = 4``.
    * ``omega_c = 10`` rad/s: the coupling (gain up to 2 on the neighbours' angles, which
      makes the chain open-loop unstable at about 1 rad/s) must be cancelled inside the
      filter's bandwidth, so ``omega_c`` is an order above the reference model and the
      chain's unstable mode; it stays below the Nyquist rate ``pi / Ts = 31`` rad/s at
      ``Ts = 0.1`` so the filtered input is still smooth.
    * ``compensate_unmatched = True``: cancel the DC effect of the unmatched part on the
      output (on the chain, ``0.2 alpha x_2`` on the angle: the law as specified). In pure
      regulation that term vanishes at DC anyway, and ``False`` is marginally better there
      (20 s cost 1.219 vs 1.241 at ``alpha = 0``).

    With these, on the paper's 3-link chain at ``Ts = 0.1`` and constant ``alpha`` in
    ``{-1, 0, 1}``, the whole closed loop (plant, predictors, filters; linear while unsaturated)
    has spectral radius <= 0.951 and every mode damping >= 0.57, and from ``x_i(0) = [0.1, 0]``
    ``|u| < 0.25``.

    The lengths of ``q_weights`` and ``poles`` depend on the agent, so they are checked by
    :func:`design` (against its ``n_x``), as is the stability of ``poles`` (negative real
    parts in continuous time, inside the unit circle in discrete time).

    Parameters
    ----------
    q_weights : tuple of float or None
        Diagonal of the LQR state weight [1/state^2] (``n_x`` entries, >= 0, not all 0) for ``k_m``;
        None: the agent's ``M``.
    r_weight : float or None
        LQR input weight [1/input^2] (> 0), times ``I``; None: the agent's ``R``.
    poles : tuple of complex or None
        If given, the ``n_x`` poles of ``A_m`` [rad/s or z] (rad/s in continuous time, ``z`` in discrete
        time; real or conjugate pairs), placed by Ackermann's formula instead of the LQR.
        Single-input agents only.
    omega_c : float
        Bandwidth of the low-pass filter ``C(s) = omega_c / (s + omega_c)`` [rad/s] (> 0).
    compensate_unmatched : bool
        Add ``H_m(0)^{-1} H_um(0) sigma_hat_um`` to the filtered input (needs ``n_y = n_u``
        and ``H_m(0)`` invertible when the agent has an unmatched part).
    """

    q_weights: tuple[float, ...] | None = None
    r_weight: float | None = None
    poles: tuple[complex, ...] | None = None
    omega_c: float = 10.0
    compensate_unmatched: bool = True

    def __post_init__(self) -> None:
        q = self.q_weights
        if q is not None:
            if (
                not isinstance(q, (list, tuple))
                or not q
                or not all(is_number(v) and not isinstance(v, complex) for v in q)
            ):
                raise ConfigError(f"l1.q_weights: expected a list of real numbers (one per state), got {q!r}")
            if not all(np.isfinite(q)) or min(q) < 0 or max(q) == 0:
                raise ConfigError(f"l1.q_weights: entries must be finite, >= 0 and not all 0, got {list(q)}")
            object.__setattr__(self, "q_weights", tuple(float(v) for v in q))
        r = self.r_weight
        if r is not None:
            if not is_number(r) or isinstance(r, complex) or not np.isfinite(r) or r <= 0:
                raise ConfigError(f"l1.r_weight: LQR input weight must be a finite number > 0, got {r!r}")
            object.__setattr__(self, "r_weight", float(r))
        if self.poles is not None:
            p = self.poles
            if not isinstance(p, (list, tuple)) or not p or not all(is_number(v) for v in p):
                raise ConfigError(f"l1.poles: expected a list of (complex) numbers, got {p!r}")
            pc = np.array(p, dtype=complex)
            if not np.all(np.isfinite(pc)):
                raise ConfigError(f"l1.poles: poles must be finite, got {list(p)}")
            # a real feedback gain needs a self-conjugate pole set
            if not np.allclose(np.sort_complex(pc), np.sort_complex(pc.conj())):
                raise ConfigError(f"l1.poles: poles must be real or complex-conjugate pairs, got {list(p)}")
            object.__setattr__(self, "poles", tuple(complex(v) for v in p))
        w = self.omega_c
        if not is_number(w) or isinstance(w, complex) or not np.isfinite(w) or w <= 0:
            raise ConfigError(f"l1.omega_c: filter bandwidth must be a finite number > 0 rad/s, got {w!r}")
        if not isinstance(self.compensate_unmatched, bool):
            raise ConfigError(f"l1.compensate_unmatched: expected true or false, got {self.compensate_unmatched!r}")
