"""Whether a closed-loop run kept its promises: every applied input certified, the true state inside the
certified set as often as its confidence says, the loop bounded (docs/reliability.md, "Control failures").

Pure: counts in, a :class:`Verdict` out. The reference loop (:mod:`~rdlmpc.agents.reference`) and the
replay of a recording (``launch/replay.py``) count the same things by the same rules (:func:`input_counted`,
:func:`inside_set`) and hand them to :func:`judge`; the command line turns a verdict into its last line and
exit code, the Python API into :class:`ControlFailed`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .base import CERTIFIED_STATUSES, STATUS_NONE

#: The kinds of control failure, in the order the last line names them, and the exit code of each
#: (the command line's; 1 and 2 stay a crash and bad input). With several, the largest code wins.
UNCERTIFIED, OUTSIDE, DIVERGED = "uncertified", "outside", "diverged"
EXIT_CODES = {UNCERTIFIED: 4, OUTSIDE: 5, DIVERGED: 6}
#: Significance of the one-sided binomial test of the containment: a run fails when, were each agent-tick
#: inside with the stated confidence ``c``, as many misses or more would come with probability below this.
#: 1e-3: a healthy run is failed about once in a thousand (the test treats agent-ticks as independent,
#: which the filter's correlated errors are not: a run near its confidence is judged loosely, one far
#: below it, e.g. 23 of 50 at c = 0.99, always).
CONTAINMENT_LEVEL = 1e-3
#: The loop diverged when ``max_k ||x(k)||`` (the true state, every agent stacked) exceeds this factor
#: times ``max(||x(0)||, DIVERGED_FLOOR)``, or anything is non-finite.
DIVERGED_GROWTH = 100.0
#: [state units] The smallest initial norm the growth is measured from (a run that starts at rest).
DIVERGED_FLOOR = 1e-3
#: Tolerance of ``x' Q^-1 x <= 1`` for the true state (round-off of the solve; the LMI imposes 1e-7).
INSIDE_TOL = 1e-9
#: Relative tolerance of the offline re-check of (*) at the applied input (:mod:`~rdlmpc.launch.replay`):
#: ``margin >= -tol * scale`` (:func:`~rdlmpc.agents.certify.input_margin`). The agent accepts the QP's input at
#: ``margin >= 0`` computed by the same function, with ``P = gamma Q^-1`` by the same arithmetic, from the same float64
#: values (the recording is bit-exact), so the re-check repeats the agent's; the tolerance only covers a
#: different BLAS summation order on another machine (a few ulps times ``cond(Q)`` per term).
MARGIN_TOL = 1e-9
#: Why an applied input is not certified (the keys of :attr:`RunCounts.uncertified`).
#: ``scheduled``, ``planned``, ``held``, ``zeroed``: the plant applied something other than the link's decision
#: for the tick (plant/policy.py); ``missing``: no certificate for the tick; ``no solution``: eq. 20 had none
#: (u = 0, status ``none``); ``check failed``: (*) does not hold at the applied input (RD-LMPC) or the
#: tick's certificate is not certified (C-MPC: ``fallback``).
POLICY_REASONS = ("scheduled", "planned", "held", "zeroed")
MISSING, NO_SOLUTION, CHECK_FAILED = "missing", "no solution", "check failed"


def input_counted(status: str | None, applied: str, margin_ok: bool, central: bool) -> str:
    """Why one applied input (a link at a tick, the plant's own input for it) is not certified, or ``""`` if it is.

    ``status``: the tick's certificate status (None: no certificate); ``applied``: what the agent applied
    (``qp``, ``law``, ``none``); ``margin_ok``: (*) holds at the applied input (RD-LMPC); ``central``: C-MPC,
    whose input is the law of its certificate, certified when the certificate is.
    """
    if status is None:
        return MISSING
    if status == STATUS_NONE:
        return NO_SOLUTION
    if central:
        return "" if status in CERTIFIED_STATUSES else CHECK_FAILED
    if applied not in ("qp", "law"):
        return NO_SOLUTION
    return "" if margin_ok else CHECK_FAILED


def inside_set(Q: np.ndarray, x: np.ndarray, tol: float) -> tuple[bool, float] | None:
    """``(x' Q^-1 x <= 1 + tol, x' Q^-1 x)``; None when ``Q`` is not a usable certificate (NaN, singular)."""
    Q = np.asarray(Q, dtype=float)
    if Q.shape != (x.size, x.size) or not np.all(np.isfinite(Q)):
        return None
    try:
        v = float(x @ np.linalg.solve(Q, x))
    except np.linalg.LinAlgError:
        return None
    return v <= 1.0 + tol, v


def binomial_tail(misses: int, n: int, p: float) -> float:
    """``P(X >= misses)`` for ``X ~ Binomial(n, p)``."""
    if misses <= 0:
        return 1.0
    if p <= 0.0:
        return 0.0
    from scipy.special import bdtrc  # P(X > k): scipy.special, a fraction of scipy.stats' import

    return float(bdtrc(misses - 1, n, p))


@dataclass
class RunCounts:
    """What :func:`judge` needs of one run.

    ``applied``: every input the plant applied, counted per link and tick (B); ``certified``: those certified
    (A); ``uncertified``: B - A by reason (:data:`POLICY_REASONS`, :data:`MISSING`, ...); ``certifies``: the
    method certifies its inputs (RD-LMPC, C-MPC). ``inside`` of ``inside_total`` agent-ticks with a certified
    set had the true state in it, at the stated ``confidence``. ``x0_norm``, ``peak_norm``: ``||x(0)||`` and
    ``max_k ||x(k)||`` of the true state; ``finite``: every true state, input and stage cost finite.
    """

    applied: int = 0
    certified: int = 0
    uncertified: dict[str, int] = field(default_factory=dict)
    certifies: bool = False
    inside: int = 0
    inside_total: int = 0
    confidence: float = 0.0
    x0_norm: float = 0.0
    peak_norm: float = 0.0
    finite: bool = True

    def not_certified(self, reason: str) -> None:
        self.uncertified[reason] = self.uncertified.get(reason, 0) + 1


@dataclass(frozen=True)
class Failure:
    kind: str  #: :data:`UNCERTIFIED`, :data:`OUTSIDE` or :data:`DIVERGED`
    text: str  #: what happened, with the figures


@dataclass(frozen=True)
class Verdict:
    """A run's control failures (none: it kept its promises) and the counts they were judged on."""

    counts: RunCounts
    failures: tuple[Failure, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(f.kind for f in self.failures)

    @property
    def exit_code(self) -> int:
        """0, or the largest :data:`EXIT_CODES` of its failures."""
        return max((EXIT_CODES[f.kind] for f in self.failures), default=0)

    def line(self) -> str:
        """The run's last line when it failed: which failures, with their figures (``""`` when ok)."""
        if self.ok:
            return ""
        return "control failed: " + "; ".join(f"{f.kind}: {f.text}" for f in self.failures)


def diverged(x0_norm: float, peak_norm: float, finite: bool) -> str:
    """Why the loop diverged (``""``: it did not), by :data:`DIVERGED_GROWTH` over the initial norm."""
    if not finite or not math.isfinite(peak_norm):
        return "a non-finite true state, input or stage cost"
    limit = DIVERGED_GROWTH * max(x0_norm, DIVERGED_FLOOR)
    if peak_norm > limit:
        return f"max ||x(k)|| = {peak_norm:.3g} > {DIVERGED_GROWTH:g} x max(||x(0)||, {DIVERGED_FLOOR:g}) = {limit:.3g}"
    return ""


def judge(c: RunCounts) -> Verdict:
    """The :class:`Verdict` of the counts ``c``."""
    out = []
    if c.certifies and c.certified < c.applied:
        why = ", ".join(f"{reason} {n}" for reason, n in sorted(c.uncertified.items(), key=lambda kv: -kv[1]))
        out.append(
            Failure(
                UNCERTIFIED,
                f"{c.applied - c.certified} of {c.applied} applied inputs not certified" + (f" ({why})" if why else ""),
            )
        )
    if c.inside_total and c.confidence > 0.0:
        misses = c.inside_total - c.inside
        p = binomial_tail(misses, c.inside_total, 1.0 - c.confidence)
        if p < CONTAINMENT_LEVEL:
            out.append(
                Failure(
                    OUTSIDE,
                    f"true state inside the certified set on {c.inside} of {c.inside_total} "
                    f"agent-ticks, below the stated confidence {c.confidence:g} (one-sided "
                    f"binomial test: p = {p:.2g} < {CONTAINMENT_LEVEL:g})",
                )
            )
    why = diverged(c.x0_norm, c.peak_norm, c.finite)
    if why:
        out.append(Failure(DIVERGED, why))
    return Verdict(counts=c, failures=tuple(out))


class ControlFailed(RuntimeError):
    """A run that completed but failed its control (:class:`Verdict`): raised by the Python API
    (``rdlmpc.launch.api.run`` and ``simulate``) unless ``run.on_control_failure = "report"``.
    ``verdict`` says which failures; ``trajectory`` holds the run all the same."""

    def __init__(self, verdict: Verdict, trajectory=None) -> None:
        super().__init__(verdict.line())
        self.verdict, self.trajectory = verdict, trajectory


__all__ = [
    "ControlFailed",
    "DIVERGED",
    "EXIT_CODES",
    "Failure",
    "INSIDE_TOL",
    "MARGIN_TOL",
    "OUTSIDE",
    "RunCounts",
    "UNCERTIFIED",
    "Verdict",
    "input_counted",
    "inside_set",
    "judge",
]
