"""Cooperative plan iterations within a sample (``rd_lmpc.iterations = p``): the neighbourhood's cost.

The method is cooperative distributed MPC with a convex-combination step (Stewart, Venkat,
Rawlings, Wright, Pannocchia, "Cooperative distributed model predictive control", Systems &
Control Letters 59 (2010) 460-469), with the plant-wide objective replaced by the neighbourhood's:
at iteration ``q`` of tick ``k`` agent ``i`` minimises, over its own input plan ``U_i`` with its
neighbours' plans fixed at their iterate ``q - 1``, the horizon cost of itself *and* its neighbours::

    J_nb(U_i) = sum_{a in {i} u N(i)} ( sum_{n=1}^{H-1} x_a(n)' M_a x_a(n) + x_a(H)' P_a x_a(H) )
                + sum_n u_i(n)' R_i u_i(n) + ||S u_i||_1

where the neighbourhood's states respond to ``U_i`` through the coupled nominal models of ``i`` and
its neighbours (:class:`Neighbourhood`, exact within the neighbourhood, the agents outside it held at
their plans), and ``P_a`` is each agent's terminal weight ``gamma_a Q_a^-1`` of this tick's
certificate (sent with the plan). The new iterate is the convex combination
``U_i <- w_i U_i* + (1 - w_i) U_i`` with ``w_i = 1 / (1 + |N(i)|)``.

Why this one (``docs/modelling.md``, "Cooperative plan iterations"): every constraint of the agent's
QP (input bounds, the certified first input of (*), which depends only on the agent's own data) is
its own, so the iterates are feasible by construction and the certified set of ``u_0`` is convex: a
convex combination of two certified first inputs is certified, so stopping after any iterate is safe.
ADMM or dual decomposition on the coupling are feasible only at convergence. When the neighbourhood
is the whole system (two agents, or a star's centre) the objective is the plant-wide horizon cost
and a fixed point of the iterations is its optimum (the plans are then mutually consistent, and
coordinate-wise optimality of a strictly convex cost with separable constraints is optimality);
``tests/test_cooperation.py`` measures the convergence on such an instance.

This module is pure maths: the matrices of ``J_nb`` as a quadratic in ``U_i``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..plant.discrete import AgentModel
from ..plant.validate import Array
from .qpproblem import prediction_matrices


@dataclass(frozen=True)
class Neighbourhood:
    """Agent ``i`` and its neighbours: the coupled nominal models as one linear system in ``U_i``.

    ``members[0]`` is ``i``; ``dims`` their ``n_x``; ``M`` their state weights; ``Gamma`` the
    ``(H n_nb, H m_i)`` response of the stacked neighbourhood states ``[x_i; x_j ...]`` at
    ``n = 1..H`` to ``U_i`` (the agents outside the neighbourhood held), ``weight`` the
    convex-combination weight ``w_i``.
    """

    members: tuple[int, ...]
    dims: tuple[int, ...]
    M: tuple[Array, ...]
    Gamma: Array
    weight: float

    @property
    def n(self) -> int:
        return sum(self.dims)

    @classmethod
    def build(cls, i: int, nominal: tuple[AgentModel, ...], M: tuple[Array, ...], horizon: int) -> Neighbourhood:
        """From every agent's nominal model (``nominal[j]`` for every ``j``) and weights ``M[j]``."""
        own = nominal[i]
        members = (i, *own.neighbours)
        dims = tuple(nominal[a].A.shape[0] for a in members)
        at = np.concatenate([[0], np.cumsum(dims)]).astype(int)
        n_nb, m = int(at[-1]), own.B.shape[1]
        A = np.zeros((n_nb, n_nb))
        for r, a in enumerate(members):
            A[at[r] : at[r + 1], at[r] : at[r + 1]] = nominal[a].A
            for b_idx, b in enumerate(nominal[a].neighbours):
                if b in members:  # couplings inside the neighbourhood; the rest is held at its plan
                    c = members.index(b)
                    A[at[r] : at[r + 1], at[c] : at[c + 1]] += nominal[a].D_block(b_idx)
        B = np.zeros((n_nb, m))
        B[: dims[0]] = own.B
        Gamma = prediction_matrices(A, B, horizon)[1]
        return cls(
            members=members,
            dims=dims,
            M=tuple(np.asarray(M[a], dtype=float) for a in members),
            Gamma=Gamma,
            weight=1.0 / len(members),
        )

    def cost(
        self, U_bar: Array, X_bar: tuple[Array, ...], P: tuple[Array | None, ...], R: Array
    ) -> tuple[Array, Array, tuple[Array, Array]]:
        """``(hessian, linear, (T_0, T_1))`` of ``J_nb`` (module docstring) as ``U' hessian U + 2 linear' U``.

        ``U_bar`` ``(H, m)``: the agent's current input plan; ``X_bar[r]`` ``(H, n_r)``: member ``r``'s
        predicted states at ``n = 1..H`` under the current plans (the agent's own under ``U_bar``);
        ``P[r]``: member ``r``'s terminal weight (None: its ``M``). The neighbourhood's states are
        ``X = X_bar + Gamma (U - U_bar)``; the agent's own terminal state is ``T_0 + T_1 U``.
        """
        H = U_bar.shape[0]
        n_nb = self.n
        Xb = np.concatenate([np.asarray(x, dtype=float).reshape(H, -1) for x in X_bar], axis=1).reshape(H * n_nb)
        w = np.zeros((H, n_nb, n_nb))
        at = 0
        for r, d in enumerate(self.dims):
            w[:, at : at + d, at : at + d] = self.M[r]
            w[H - 1, at : at + d, at : at + d] = self.M[r] if P[r] is None else 0.5 * (P[r] + P[r].T)
            at += d
        Wd = np.zeros((H * n_nb, H * n_nb))
        for n in range(H):
            Wd[n * n_nb : (n + 1) * n_nb, n * n_nb : (n + 1) * n_nb] = w[n]
        G = self.Gamma
        Ub = np.asarray(U_bar, dtype=float).reshape(-1)
        c0 = Xb - G @ Ub  # X = c0 + G U
        GtW = G.T @ Wd
        hessian = GtW @ G + np.kron(np.eye(H), R)
        linear = GtW @ c0
        rows = slice((H - 1) * n_nb, (H - 1) * n_nb + self.dims[0])
        return hessian, linear, (c0[rows], G[rows])


def rollout(model: AgentModel, x0: Array, U: Array, z: Array) -> Array:
    """``x_0..x_H`` ``(H + 1, n)`` of ``x+ = A x + B u + D z`` under ``U`` ``(H, m)`` and ``z`` ``(H, p)``."""
    H = U.shape[0]
    out = np.zeros((H + 1, x0.shape[0]))
    out[0] = x0
    for n in range(H):
        out[n + 1] = model.A @ out[n] + model.B @ U[n] + (model.D @ z[n] if z.size else 0.0)
    return out


__all__ = ["Neighbourhood", "rollout"]
