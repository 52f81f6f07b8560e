"""D-MPC's tuning, :class:`DMPCParams`: the ``[d_mpc]`` table of the configuration.

Owned by the controller (:mod:`~rdlmpc.agents.dmpc`), kept apart from it so that the
configuration checks these values without importing the controller and its solvers.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..plant.validate import ConfigError, integer


@dataclass(frozen=True)
class DMPCParams:
    """Tuning of D-MPC; the weights are the system's.

    Parameters
    ----------
    S : float
        Lasso weight [1/input] of ``||S u||_1``; 0: the plain QP.
    horizon : int
        QP horizon ``H >= 1`` [ticks].
    """

    S: float = 0.0
    horizon: int = 20

    def __post_init__(self) -> None:
        if not self.S >= 0:
            raise ConfigError(f"d_mpc.S: must be >= 0, got {self.S}")
        integer("d_mpc.horizon", self.horizon, 1)
