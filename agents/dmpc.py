"""D-MPC: non-robust distributed MPC (the paper's refs [12, 15]; math notes, section 5).

Each agent solves a finite-horizon QP on its **nominal** model (``alpha_i = 0``), taking its
neighbours' predicted trajectories from their previous step as known inputs, with the
local LQR cost-to-go (discrete Riccati solution of the decoupled nominal link) as terminal
cost and no terminal set. It knows nothing of the polytope: that is the point of comparing.
"""

from __future__ import annotations

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array
from .base import ControlDecision, LocalObservation, predict_neighbours, saturate
from .compiled import ProblemCache
from .dmpc_params import DMPCParams
from .horizon_qp import HorizonQP


class DistributedMPC:
    """Nominal D-MPC for one agent (implements :class:`~rdlmpc.agents.base.LinkController`)."""

    def __init__(
        self,
        nominal: AgentModel,
        u_max: Array,
        params: DMPCParams = DMPCParams(),
        cache: ProblemCache | None = None,
        *,
        M: Array | None = None,
        R: Array | None = None,
    ) -> None:
        """``M``, ``R``: the agent's weights of eq. 14 (default ``I``)."""
        n, m = nominal.B.shape
        self.params = params
        self.u_max = np.asarray(u_max, dtype=float)
        M = np.eye(n) if M is None else np.asarray(M, dtype=float)
        R = np.eye(m) if R is None else np.asarray(R, dtype=float)
        from scipy.linalg import solve_discrete_are  # here: an RD-LMPC agent, which imports this module, never needs it

        self.P = solve_discrete_are(nominal.A, nominal.B, M, R)
        self.qp = HorizonQP(
            nominal, M, R, params.S * np.eye(m), self.u_max, params.horizon, terminal_set=False, cache=cache
        )
        # LQR gain, used when the QP fails (the applied input is still saturated).
        self.F = -np.linalg.solve(R + nominal.B.T @ self.P @ nominal.B, nominal.B.T @ self.P @ nominal.A)
        self.n = n
        self.neighbour_dims = nominal.neighbour_dims

    def warm_up(self, obs: LocalObservation) -> None:
        """Compile the QP with one solve (D-MPC keeps no state between steps)."""
        self.step(obs)

    def step(self, obs: LocalObservation) -> ControlDecision:
        x = np.asarray(obs.x_hat, dtype=float)
        z = predict_neighbours(obs, self.params.horizon, self.neighbour_dims)
        qp = self.qp.solve(x, z, self.P)
        if qp.ok:
            u_plan = np.array([saturate(u, self.u_max) for u in qp.u[1:]]).reshape(-1, qp.u.shape[1])
            return ControlDecision(u=saturate(qp.u[0], self.u_max), plan=qp.x[1:], qp_status=qp.status, u_plan=u_plan)
        return ControlDecision(u=saturate(self.F @ x, self.u_max), plan=np.zeros((0, self.n)), qp_status=qp.status)
