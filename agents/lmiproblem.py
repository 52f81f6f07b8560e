"""The per-agent robust LMI's statement (eq. 20): the one DPP cvxpy problem :func:`lmi_problem`.

The formulation, its scaling and its checks are in :mod:`~rdlmpc.agents.lmi`'s docstring;
:class:`~rdlmpc.agents.lmi.AgentLMI` fills the Parameters each step and checks the answer by eigenvalues.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import cvxpy as cp


def _sym(m: cp.Expression) -> cp.Expression:
    # The blocks are symmetric by construction; symmetrising makes that explicit to cvxpy.
    return 0.5 * (m + m.T)


def lmi_problem(
    n: int, m: int, p: int, n_vertices: int, tie_break: float, margin: float, feedforward: bool = True
) -> cp.Problem:
    """Eq. 20 as one DPP cvxpy problem, every datum a named Parameter (:mod:`~rdlmpc.agents.lmi`'s docstring).

    Long, as the LMI's blocks are written out one after another, as in the paper's eq. 20.

    Parameters: ``x_normalised`` (n), ``error_shape`` (n, n), ``alpha``, ``one_minus_alpha_beta``,
    ``beta_inv``, ``inverse_input_bound_y`` (m), ``inverse_input_bound_k`` (m; with neighbours and
    ``feedforward`` only), ``M_half`` (n, n), ``R_half`` (m, m) and, per vertex ``l``, ``A_l`` (n, n),
    ``B_l`` (n, m), ``D_l`` (n, p). Variables: ``gamma``, ``Q`` (symmetric), ``Y``, ``K`` (absent, i.e.
    zero, without ``feedforward``), ``containment_multiplier``, ``input_slack`` (``m > 1`` only).
    Constraint ``j`` is block ``j`` of :attr:`AgentLMI.names`, imposed ``>= margin I`` (and, for
    ``m > 1``, ``diag(input_slack) <= 1 - margin``).

    The input block is KBM's ``[[X, D Y], [Y' D, Q]] >= 0`` (``D = diag(1/u_max)``) without neighbours
    or without ``feedforward``; with both, Young's ``[[X, D_y Y, D_k K], [., Q, 0], [., 0, I/beta]]`` with
    ``D_y = diag(sqrt(1 + theta) / u_max)``, ``D_k = diag(sqrt(1 + 1/theta) / u_max)`` (``docs/modelling.md``,
    "The input bound without sqrt2").

    The first block puts the estimation-error ellipsoid ``{x + E w : ||w|| <= 1}`` inside
    ``{x : x' Q^-1 x <= 1}`` (S-procedure, lossless for one ellipsoid in another; ``docs/modelling.md``)::

        [ 1 - lam   0      x' ]
        [ 0         lam I  E' ]  >= 0        (E = 0: the estimate itself, [[1, x'], [x, Q]] >= 0)
        [ x         E      Q  ]

    Without ``feedforward`` the law is ``u = F x``: it does not depend on ``z``, so (*) holds at the
    law's input for every ``z`` at once, which is what a certified *applied* input needs.
    """
    import cvxpy as cp

    x = cp.Parameter(n, name="x_normalised")
    E = cp.Parameter((n, n), name="error_shape")
    lam = cp.Variable(nonneg=True, name="containment_multiplier")
    one_minus_ab = cp.Parameter(nonneg=True, name="one_minus_alpha_beta")
    # 1 / u_max (normalised): the input LMI is written after the congruence diag(1/u_max, I, I),
    # so its data stay of order one however small ||x|| is (rho = u_max^2 / s^2 would not); with a neighbour
    # term, times Young's sqrt(1 + theta) (and sqrt(1 + 1/theta) in inverse_input_bound_k).
    u_y = cp.Parameter(m, nonneg=True, name="inverse_input_bound_y")
    Mh = cp.Parameter((n, n), name="M_half")
    Rh = cp.Parameter((m, m), name="R_half")
    g = cp.Variable(name="gamma")
    Q = cp.Variable((n, n), symmetric=True, name="Q")
    Y = cp.Variable((m, n), name="Y")
    Im, In = np.eye(m), np.eye(n)
    xcol = cp.reshape(x, (n, 1), order="F")
    one = np.ones((1, 1))
    blocks = [
        cp.bmat(
            [
                [one - cp.reshape(lam, (1, 1), order="F"), np.zeros((1, n)), xcol.T],
                [np.zeros((n, 1)), lam * In, E.T],
                [xcol, E, Q],
            ]
        )
    ]
    DY = cp.diag(u_y) @ Y
    # m = 1: the row's bound is the block's top-left 1 itself; m > 1: KBM's slack X with X_hh <= 1, so each
    # row is bounded on its own (I - W S^-1 W' >= 0 would also bound the cross terms, which nothing needs).
    X = np.eye(1) if m == 1 else cp.Variable((m, m), symmetric=True, name="input_slack")
    if p == 0:
        # No neighbours (one agent alone, a platoon's leader): no z, so no alpha, K or beta; the
        # blocks of eq. 20 without their z rows and columns (KBM's, with the 1 - alpha beta factor).
        for l in range(n_vertices):
            A = cp.Parameter((n, n), name=f"A_{l}")
            B = cp.Parameter((n, m), name=f"B_{l}")
            V = A @ Q + B @ Y
            blocks.append(
                cp.bmat(
                    [
                        [one_minus_ab * Q, V.T, (Rh @ Y).T, (Mh @ Q).T],
                        [V, Q, np.zeros((n, m)), np.zeros((n, n))],
                        [Rh @ Y, np.zeros((m, n)), g * Im, np.zeros((m, n))],
                        [Mh @ Q, np.zeros((n, n)), np.zeros((n, m)), g * In],
                    ]
                )
            )
    else:
        alpha = cp.Parameter(nonneg=True, name="alpha")
        beta_inv = cp.Parameter(nonneg=True, name="beta_inv")
        K = cp.Variable((m, p), name="K") if feedforward else cp.Constant(np.zeros((m, p)))
        Ip = np.eye(p)
        for l in range(n_vertices):
            A = cp.Parameter((n, n), name=f"A_{l}")
            B = cp.Parameter((n, m), name=f"B_{l}")
            D = cp.Parameter((n, p), name=f"D_{l}")
            V = A @ Q + B @ Y
            N = D + B @ K
            blocks.append(
                cp.bmat(
                    [
                        [one_minus_ab * Q, np.zeros((n, p)), V.T, (Rh @ Y).T, (Mh @ Q).T],
                        [np.zeros((p, n)), alpha * Ip, N.T, (Rh @ K).T, np.zeros((p, n))],
                        [V, N, Q, np.zeros((n, m)), np.zeros((n, n))],
                        [Rh @ Y, Rh @ K, np.zeros((m, n)), g * Im, np.zeros((m, n))],
                        [Mh @ Q, np.zeros((n, p)), np.zeros((n, n)), np.zeros((n, m)), g * In],
                    ]
                )
            )
    if p == 0 or not feedforward:
        # u = F x: |u_h| <= u_max_h on the ellipsoid iff F_h Q F_h' <= u_max_h^2, KBM's input LMI (no Young factor)
        blocks.append(cp.bmat([[X, DY], [DY.T, Q]]))
    else:
        # |u_h|^2 <= (1 + theta_h)|F_h x|^2 + (1 + 1/theta_h)|K_h z|^2 (Young), the rows scaled by the two
        # Parameters (docs/modelling.md, "The input bound without sqrt2")
        u_k = cp.Parameter(m, nonneg=True, name="inverse_input_bound_k")
        DK = cp.diag(u_k) @ K
        blocks.append(
            cp.bmat(
                [
                    [X, DY, DK],
                    [DY.T, Q, np.zeros((n, p))],
                    [DK.T, np.zeros((p, n)), beta_inv * Ip],
                ]
            )
        )
    objective = g + tie_break * cp.sum_squares(K) if p and feedforward else g
    cons = [_sym(b) >> margin * np.eye(b.shape[0]) for b in blocks]
    if m > 1:
        cons.append(cp.diag(X) <= 1.0 - margin)
    problem = cp.Problem(cp.Minimize(objective), cons)
    if not problem.is_dpp():
        raise AssertionError("AgentLMI: the problem is not DPP")  # guarded by a test too
    return problem
