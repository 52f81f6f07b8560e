"""C-MPC's tuning, :class:`CMPCParams` (the ``[c_mpc]`` table), and the size check it sets.

Owned by the controller (:mod:`~rdlmpc.agents.cmpc`), kept apart from it so that the
configuration checks these values, and refuses a system too large for one KBM step, without
importing the controller and cvxpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..plant.validate import ConfigError, integer
from .base import BACKENDS

if TYPE_CHECKING:
    from ..plant.discrete import DiscreteSystem


#: The C-MPC step's time model: ``_T_REF`` [s] at the paper's chain's size (8 vertices, 6 states), growing as
#: size to ``_EXPONENT``; fitted to the series in ``docs/performance.md`` (Clarabel through cvxpy).
_T_REF, _SIZE_REF, _EXPONENT = 0.14, 8 * 6**2, 1.6


def estimated_step_time(n_vertices: int, n_states: int) -> float:
    """Rough seconds per C-MPC step: ``_T_REF * (V n^2 / _SIZE_REF)^_EXPONENT`` (fitted on N = 3, 5, 8 chains)."""
    return _T_REF * (n_vertices * n_states**2 / _SIZE_REF) ** _EXPONENT


@dataclass(frozen=True)
class CMPCParams:
    """Tuning of C-MPC; the weights of eq. 14 are the system's (``blockdiag(M_i)``, ``blockdiag(R_i)``).

    Parameters
    ----------
    margin : float
        Each LMI is imposed as ``>= margin I`` [-].
    cert_tol : float
        Smallest eigenvalue accepted for a block [-] (normalised units).
    backend : str
        ``cvxpy`` (``problem.solve``) or ``fast`` (Clarabel called directly).
    max_vertices : int
        Refuse a system whose polytope has more vertices than this (one LMI block each).
    """

    margin: float = 1e-7
    cert_tol: float = 1e-7
    backend: str = "cvxpy"
    max_vertices: int = 256

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"c_mpc.backend: expected one of {list(BACKENDS)}, got {self.backend!r}")
        integer("c_mpc.max_vertices", self.max_vertices, 1)


def check_size(discrete: DiscreteSystem, params: CMPCParams) -> None:
    """Refuse (ConfigError) a system whose vertex count exceeds ``params.max_vertices``."""
    system = discrete.system
    V = system.n_whole_vertices
    if V > params.max_vertices:
        per = (
            " x ".join(str(a.n_vertices) for a in system.agents)
            if system.n_agents <= 8
            else f"{system.n_agents} agents"
        )
        raise ConfigError(
            f"c_mpc.max_vertices: the whole system has {V} vertices ({per}), more than {params.max_vertices}; one "
            f"KBM step would take about {estimated_step_time(V, system.n_states):.3g} s. Raise c_mpc.max_vertices "
            "to run it anyway, or use a distributed method"
        )
