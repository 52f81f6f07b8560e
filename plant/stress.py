"""A system with its uncertainty widened: every vertex moved away from the polytope's centre by a factor.

``widen(system, s)`` maps each vertex ``V_l`` of every agent's ``A_ii``, ``B_i`` and of every coupling
given per vertex to ``c + s (V_l - c)``, with ``c`` the polytope's centre (the mean of the agent's
vertices, as :meth:`~rdlmpc.plant.system.System.whole` takes it). The centre, and so the nominal model
every filter and D-MPC use, is unchanged; only the spread grows (``s > 1``) or shrinks (``s < 1``).

The scaling is done in the system's own time domain, i.e. on the continuous matrices of a
continuous-time system, before any discretisation: the physical parameter ranges widen, as raising
``chain.uncertainty`` does on the paper's chain (there ``widen(chain, s)`` is the chain with
``uncertainty`` times ``s``). Scaling the discretised vertices instead would be another polytope.

Pure code: numpy only (the stress study, ``rdlmpc compare --stress``, is in ``launch/stress.py``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .system import Coupling, System
from .validate import Array, ConfigError


def widen_vertices(mats: tuple[Array, ...], s: float) -> tuple[Array, ...]:
    """``c + s (V_l - c)`` for each ``V_l`` of ``mats``, ``c`` their mean.

    Written ``V_l + (s - 1)(V_l - c)`` so that ``s = 1`` returns every matrix bit for bit.
    """
    c = np.mean(np.stack(mats), axis=0)
    return tuple(np.asarray(v) + (s - 1.0) * (np.asarray(v) - c) for v in mats)


def widen(system: System, s: float) -> System:
    """``system`` with its vertices' spread about the centre times ``s`` (``s >= 0``; module docstring)."""
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or s < 0:
        raise ConfigError(f"spread factor: expected a finite number >= 0, got {s!r}")
    s = float(s)
    agents = tuple(dataclasses.replace(a, A=widen_vertices(a.A, s), B=widen_vertices(a.B, s)) for a in system.agents)
    couplings = tuple(
        Coupling(src=c.src, dst=c.dst, A=widen_vertices(c.A, s) if len(c.A) > 1 else c.A) for c in system.couplings
    )
    return System(agents=agents, couplings=couplings, time=system.time, name=system.name)


__all__ = ["widen", "widen_vertices"]
