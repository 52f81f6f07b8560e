"""Stabilisability and detectability of the discrete models, by the PBH test (pure: numpy only).

A discrete pair ``(A, B)`` is stabilisable when every mode on or outside the unit circle is
reachable (Popov-Belevitch-Hautus)::

    rank [A - mu I, B] = n     for every eigenvalue mu of A with |mu| >= 1,

and ``(A, C)`` is detectable when its dual ``(A', C')`` is stabilisable (``rank [A - mu I; C] = n``).
The run's controllers act on the discretised models (:class:`~rdlmpc.plant.discrete.AgentModel`), so
that is where the test runs: a continuous system whose sample time ``Ts`` makes two modes alias
(``e^{a Ts}`` equal for two eigenvalues ``a``) can lose its reachability there and only there.

**The numerical rank.** ``[A - mu I, B]`` has full row rank when its ``n``-th singular value is above
:data:`PBH_RTOL` times ``||[A, B]||_2``, the model's scale (not the PBH matrix's own: sampled at its period an
oscillator has ``Phi = I`` and ``Gamma = 0`` up to rounding, and ``[Phi - I, Gamma]`` is all rounding, its
singular values alike; against ``||[Phi, Gamma]|| = 1`` they are ``1e-16``). Multiplying ``A`` and ``B`` by one
number moves ``mu`` off or onto the unit circle, so only a change of the input's units leaves the test as it
is up to the ratio; a change of the state's, a similarity, changes the ratio too, so a model whose entries
span many decades should be scaled before it is judged. Why ``1e-9``: the computed ``mu`` is an exact eigenvalue of
``A + E`` with
``||E|| <= c n eps ||A||`` (backward stability of the QR algorithm), and at it an exactly unreachable
mode's PBH matrix has ``sigma_min`` of order ``||E||`` times the mode's condition (for a defective mode,
a Jordan block of size ``k``, the eigenvalue moves by ``(eps kappa)^(1/k)`` but ``sigma_min`` only by
``eps kappa``, as the ``k``-th power of that). With ``eps = 2.2e-16`` the tolerance leaves room for a
condition of about ``1e6`` over ``n`` before an unreachable mode could read as reachable; the other way,
a mode that the input reaches with a gain below ``1e-9`` of the model's scale is refused, since holding
it would take inputs ``1e9`` times the state's size. A mode counts as not asymptotically stable when
``|mu| >= 1 -`` :data:`UNIT_CIRCLE_TOL` (an integrator's ``mu = 1`` computed as ``1 - 1e-15`` is one).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

from .discrete import DiscreteSystem
from .system import System
from .validate import Array

__all__ = [
    "PBH_RTOL",
    "UNIT_CIRCLE_TOL",
    "WHOLE_VERTEX_LIMIT",
    "Mode",
    "unreachable_modes",
    "unobservable_modes",
    "stabilisable",
    "detectable",
    "model_defects",
]

#: The PBH matrix's ``n``-th singular value over ``||[A, B]||_2`` at or below which its rank counts as deficient
#: (module docstring).
PBH_RTOL = 1e-9
#: Modes with ``|mu| >= 1 - UNIT_CIRCLE_TOL`` must be reachable (observable): an integrator's computed
#: ``mu = 1`` may be a rounding below 1, and a mode that close to the circle decays in no useful time.
UNIT_CIRCLE_TOL = 1e-9
#: The whole coupled system is tested at every combination of its agents' vertices up to this many (six
#: agents of two vertices): each is one ZOH and a few SVDs of the whole model. Past it, per agent only.
WHOLE_VERTEX_LIMIT = 64


@dataclass(frozen=True)
class Mode:
    """A mode that fails the PBH test: its eigenvalue and the relative smallest singular value there."""

    mu: complex
    sigma_ratio: float  #: the PBH matrix's ``n``-th singular value at ``mu`` over ``||[A, B]||_2`` (``<= PBH_RTOL``)
    direction: Array  #: the left singular vector of ``sigma_min``: the state direction the input (output) misses

    def describe(self) -> str:
        """``mode mu = 1.2 (|mu| 1.2)`` or ``mode mu = 0.9+0.5j (|mu| 1.03)``."""
        mu = complex(self.mu)
        text = f"{mu.real:.4g}" if abs(mu.imag) <= 1e-12 * max(1.0, abs(mu)) else f"{mu.real:.4g}{mu.imag:+.4g}j"
        return f"mode mu = {text} (|mu| {abs(mu):.4g})"


def unreachable_modes(A: Array, B: Array, *, rtol: float = PBH_RTOL, continuous: bool = False) -> list[Mode]:
    """The eigenvalues ``mu`` of ``A`` with ``|mu| >= 1 - UNIT_CIRCLE_TOL`` at which ``[A - mu I, B]`` has
    rank below ``n`` (module docstring's tolerance): empty when ``(A, B)`` is stabilisable.

    One entry per computed eigenvalue (a complex pair gives two); ``B`` may have no columns (then every such mode).
    ``continuous``: the pair is a continuous-time one, whose modes to test are those with
    ``Re(mu) >= -UNIT_CIRCLE_TOL max(1, ||A||)`` (used to tell a model that sampling spoils from one that is wrong).
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    B = np.asarray(B, dtype=float).reshape(n, -1)
    out: list[Mode] = []
    scale = max(1.0, float(np.linalg.norm(A, 2))) if continuous else 1.0
    scale_AB = float(np.linalg.norm(np.hstack([A, B]), 2))  # the model's scale (module docstring)
    for mu in np.linalg.eigvals(A):
        if (mu.real < -UNIT_CIRCLE_TOL * scale) if continuous else (abs(mu) < 1.0 - UNIT_CIRCLE_TOL):
            continue
        P = np.hstack([A - mu * np.eye(n), B]).astype(complex)
        U, s, _ = np.linalg.svd(P)
        # n rows: the n-th singular value is the smallest of the row space (zero when a row combination vanishes)
        smin = float(s[n - 1]) if s.size >= n else 0.0
        if scale_AB == 0.0 or smin <= rtol * scale_AB:
            out.append(Mode(mu=complex(mu), sigma_ratio=smin / scale_AB if scale_AB else 0.0, direction=U[:, n - 1]))
    return out


def unobservable_modes(A: Array, C: Array, *, rtol: float = PBH_RTOL, continuous: bool = False) -> list[Mode]:
    """The eigenvalues ``mu`` of ``A`` with ``|mu| >= 1 - UNIT_CIRCLE_TOL`` at which ``[A - mu I; C]`` has rank
    below ``n``: empty when ``(A, C)`` is detectable (the dual of :func:`unreachable_modes`)."""
    A = np.asarray(A, dtype=float)
    C = np.asarray(C, dtype=float).reshape(-1, A.shape[0])
    return [
        Mode(mu=np.conj(m.mu), sigma_ratio=m.sigma_ratio, direction=np.conj(m.direction))
        for m in unreachable_modes(A.T, C.T, rtol=rtol, continuous=continuous)
    ]


def stabilisable(A: Array, B: Array, *, rtol: float = PBH_RTOL) -> bool:
    """``(A, B)`` is stabilisable (discrete time; :func:`unreachable_modes` is empty)."""
    return not unreachable_modes(A, B, rtol=rtol)


def detectable(A: Array, C: Array, *, rtol: float = PBH_RTOL) -> bool:
    """``(A, C)`` is detectable (discrete time; :func:`unobservable_modes` is empty)."""
    return not unobservable_modes(A, C, rtol=rtol)


def _along(direction: Array, names: tuple[str, ...]) -> str:
    """The state a mode's direction weighs most (``x2``), for the message."""
    return names[int(np.argmax(np.abs(direction)))]


def _agent_defect(system: System, discrete: DiscreteSystem, i: int) -> str | None:
    """Agent ``i``'s first failure of the PBH tests at its vertices, as a sentence; None when it passes."""
    a = system.agents[i]
    for l, v in enumerate(discrete.vertices[i]):
        where = f"agent {a.name!r} at vertex {l}"
        for modes, what, fix in (
            (unreachable_modes(v.A, v.B), "not stabilisable", "reached by its input B"),
            (unobservable_modes(v.A, v.C), "not detectable", "seen by its output C"),
        ):
            if not modes:
                continue
            m = modes[0]
            x = _along(m.direction, a.state_names)
            lam = np.zeros(a.n_vertices)
            lam[l] = 1.0
            A_c, B_c, _ = system.agent_matrices(i, lam)
            sampled = system.time == "continuous" and not (
                unreachable_modes(A_c, B_c, continuous=True)
                if fix.endswith("B")
                else unobservable_modes(A_c, a.C, continuous=True)
            )
            if sampled:
                change = (
                    f"the continuous model passes, so sampling at Ts = {discrete.Ts:g} s hides the mode "
                    "(two modes alias): change run.Ts"
                )
            elif fix.endswith("B"):
                change = f"give B a column that acts on {x}, or make that mode stable in A"
            else:
                change = f"measure {x} (a row of C), or make that mode stable in A"
            return (
                f"{where} is {what}: {m.describe()} along {x} is not {fix} (PBH: sigma_min/||[A B]|| "
                f"{m.sigma_ratio:.2g} <= {PBH_RTOL:g}); {change}"
            )
    return None


def model_defects(discrete: DiscreteSystem, *, per_agent: bool = True, whole: bool = True) -> list[str]:
    """Every PBH failure of ``discrete``'s models, one sentence each (empty: all pass).

    ``per_agent``: each agent's ``(A_l, B_l)`` stabilisable and ``(A_l, C)`` detectable at each of its
    vertices ``l`` (its own controller and filter work on these; the neighbours' states enter as known
    inputs). ``whole``: the coupled system's ``(Phi, Gamma)`` and ``(Phi, blockdiag C_i)`` at every
    combination of the agents' vertices, when there are at most :data:`WHOLE_VERTEX_LIMIT` of them.
    """
    system = discrete.system
    out = []
    if per_agent:
        out += [d for d in (_agent_defect(system, discrete, i) for i in range(system.n_agents)) if d is not None]
    if whole and system.n_whole_vertices <= WHOLE_VERTEX_LIMIT:
        names = tuple(f"{a.name}.{x}" for a in system.agents for x in a.state_names)
        C = system.output_matrix()
        combos = list(product(*(range(a.n_vertices) for a in system.agents)))
        for v, (Phi, Gam) in zip(combos, discrete.whole_vertices()):
            for modes, what, fix in (
                (unreachable_modes(Phi, Gam), "not stabilisable", "reached by any input"),
                (unobservable_modes(Phi, C), "not detectable", "seen by any output"),
            ):
                if modes:
                    m = modes[0]
                    out.append(
                        f"the coupled system at vertices {list(v)} is {what}: {m.describe()} along "
                        f"{_along(m.direction, names)} is not {fix} (PBH: sigma_min/||[A B]|| "
                        f"{m.sigma_ratio:.2g} <= {PBH_RTOL:g}); change the inputs (B), outputs (C) or couplings"
                    )
                    return out
    return out
