"""Replay's re-check of eq. 20's containment block and of the filter's error set (docs/modelling.md).

Since Certificate version 3 a certificate records (version 4: the tick's Control) the error shape ``E`` of the set
``{x_hat + E w : ||w|| <= 1}`` it certifies and the block's multiplier ``lambda``, so the block is
re-checked exactly, and the true state (``plant/truth``) is checked against the set itself: what the
filter's bound (noise and model error, ``docs/modelling.md``) claims, apart from the controller.
"""

from __future__ import annotations

import numpy as np

from ..agents.base import LMICertificate

#: Tolerance of ``w'w <= 1`` for the true state in the error set (round-off of the least-squares solve).
INSIDE_TOL = 1e-9


def recheck_containment(cert: LMICertificate) -> float | None:
    """Relative smallest eigenvalue of eq. 20's containment block ``[[1 - lam, 0, x'], [0, lam I, E'], [x, E, Q]]``
    at the recorded ``x(k|k)``, error shape ``E`` and multiplier ``lam`` (None: not recorded, e.g. a version-2
    certificate). Congruent, by ``diag(1, I, I / sqrt(c))`` with ``c = lambda_max(Q)``, to the block with
    ``Q / c``, ``x / sqrt(c)``, ``E / sqrt(c)``: the same sign, on order-one data."""
    E, lam, x = np.array(cert.error_shape), float(cert.containment_multiplier), np.array(cert.x_hat)
    if not (np.all(np.isfinite(E)) and np.isfinite(lam) and np.all(np.isfinite(x))):
        return None
    Q = np.array(cert.Q)
    n = Q.shape[0]
    c = float(np.linalg.eigvalsh(Q).max())
    r = np.sqrt(c)
    b = np.zeros((1 + 2 * n, 1 + 2 * n))
    b[0, 0] = 1.0 - lam
    b[1 : 1 + n, 1 : 1 + n] = lam * np.eye(n)
    b[1 + n :, 0], b[0, 1 + n :] = x / r, x / r
    b[1 + n :, 1 : 1 + n], b[1 : 1 + n, 1 + n :] = E / r, E.T / r
    b[1 + n :, 1 + n :] = Q / c
    return float(np.linalg.eigvalsh(b).min()) / max(1.0, float(np.abs(b).max()))


def in_error_set(cert: LMICertificate, x: np.ndarray) -> bool:
    """Whether the true ``x`` is in the recorded error set ``{x_hat + E w : ||w|| <= 1}`` (up to :data:`INSIDE_TOL`)."""
    E, d = np.array(cert.error_shape), np.asarray(x, dtype=float) - np.array(cert.x_hat)
    w = np.linalg.lstsq(E, d, rcond=None)[0]
    return bool(w @ w <= 1.0 + INSIDE_TOL and np.linalg.norm(E @ w - d) <= INSIDE_TOL * max(1.0, np.linalg.norm(d)))


def tally_containment(s, c: LMICertificate, x: np.ndarray, tol: float) -> None:
    """Count one certified certificate into the replay ``Summary`` ``s``: its containment block re-checked
    (relative smallest eigenvalue ``>= -tol``) and the true ``x`` in its error set; nothing when not recorded."""
    w = recheck_containment(c)
    if w is None:
        return
    s.contained_total += 1
    s.contained += w >= -tol
    s.worst_containment = min(s.worst_containment, w)
    s.in_error_set += in_error_set(c, x)


def containment_lines(s) -> list[str]:
    """Replay's line for the counts of :func:`tally_containment` (none when nothing was recorded)."""
    if not s.contained_total:
        return []
    return [
        f"error set inside certified set: {s.contained}/{s.contained_total} re-checked (worst relative min "
        f"eigenvalue {s.worst_containment:.2e}); true state inside its error set: "
        f"{100.0 * s.in_error_set / s.contained_total:.2f} %"
    ]
