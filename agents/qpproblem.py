"""The condensed Lasso QP's statement: the DPP problem (:func:`qp_problem`) and the prediction matrices that
condense it (:func:`prediction_matrices`). The formulation is in :mod:`~rdlmpc.agents.horizon_qp`'s docstring;
:class:`~rdlmpc.agents.horizon_qp.HorizonQP` computes the Parameters' values each step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..plant.validate import Array

if TYPE_CHECKING:
    import cvxpy as cp


def qp_problem(
    n: int,
    m: int,
    q: int,
    H: int,
    lasso: bool,
    terminal_set: bool,
    terminal_penalty: float,
    cert_vertices: int = 0,
    p: int = 0,
    cert_margin: float = 1e-7,
    cert_form: str = "sdp",
) -> cp.Problem:
    """The condensed Lasso QP (:mod:`~rdlmpc.agents.horizon_qp`'s docstring) as one DPP cvxpy problem.

    Long, as a problem's statement is best read whole: one Parameter or constraint per line,
    in the order of the module docstring's formulation.

    Parameters: ``cost_factor`` ``L`` (Hm, Hm) and ``cost_offset`` ``c`` (Hm) with
    ``||L U + c||^2 = U' H_k U + 2 f_k' U + const``; ``lasso_weight`` (q, m); ``u_max`` (m);
    ``terminal_set_map`` (n, Hm) and ``terminal_set_offset`` (n). Variables: ``U`` (Hm), stacked
    ``[u_0; ...; u_{H-1}]``, and with the terminal set ``terminal_slack``.

    With ``cert_vertices = L > 0`` the first input ``u = u_0`` must satisfy (*) of the math notes for
    every vertex and every ``||z||^2 <= beta`` (``docs/modelling.md``, "Certified applied input"): per
    vertex ``l``, with a multiplier ``tau_l >= 0`` (S-procedure, lossless for one ball) and ``G' G = P``
    (the Schur complement of the identity blocks is the S-lemma condition, ``docs/modelling.md``)::

        [ (ag + tau_l) I   0                 (G D_l)'              0         ]
        [ 0                s0 - tau_l beta   (G (A_l x + B_l u))'  (R^.5 u)' ]  >= cert_margin I
        [ G D_l            G (A_l x + B_l u) I                     0         ]
        [ 0                R^.5 u            0                     I         ]

    ``ag = alpha gamma``, ``s0 = (1 - alpha beta) x'Px - x'Mx``; Parameters ``cert_GD_l`` (n, p),
    ``cert_GB_l`` (n, m), ``cert_Gc_l`` (n) (``G A_l x``), ``cert_s0``, ``cert_ag``, ``cert_beta``, ``R_half``.

    ``cert_form = "soc"``: the multipliers are fixed beforehand (``tau_l``, from the exact dual at the LMI
    law's input), and the Schur complement of the block above with respect to its ``z`` rows is a
    second-order cone in ``u`` alone, an inner approximation of the certified set, exact at the optimal
    ``tau_l`` (``docs/modelling.md``)::

        || cert_c_l + cert_T_l u || <= cert_rhs_l,   cert_T_l = [G B_l; R^.5; W_l^.5 D_l'P B_l],
        cert_c_l = [G A_l x; 0; W_l^.5 D_l'P A_l x],  W_l = (tau_l I - D_l'P D_l + alpha gamma I)^-1,
        cert_rhs_l = sqrt(max(0, s0 - tau_l beta - cert_margin))

    ``cert_form = "interval"`` (one input, ``m = 1``): the same cones are intervals of ``u``, intersected over
    the vertices in numpy: two linear constraints ``cert_lo <= u_0 <= cert_hi``, the same set, no cone.
    (Moving ``D'PD`` into the data and ``||G c||^2 + ||R^.5 u||^2`` into a second-order cone gives a
    ``(p + 1)`` block instead: faster, but its input fails the exact check far more often, so this form
    is kept.)
    """
    import cvxpy as cp

    Hm = H * m
    L = cp.Parameter((Hm, Hm), name="cost_factor")
    c = cp.Parameter(Hm, name="cost_offset")
    S = cp.Parameter((q, m), name="lasso_weight")
    umax = cp.Parameter(m, nonneg=True, name="u_max")
    U = cp.Variable(Hm, name="U")
    cost = cp.sum_squares(L @ U + c)
    # |u_n| <= u_max as two linear inequalities: cp.abs would add H m epigraph variables and
    # 3 H m rows for the same set (a fifth of the Clarabel solve time).
    tile = np.kron(np.ones((H, 1)), np.eye(m))  # U-shaped copy of u_max
    cons = [U <= tile @ umax, -U <= tile @ umax]
    if lasso:
        for k in range(H):
            cost += cp.norm1(S @ U[k * m : (k + 1) * m])
    if terminal_set:
        G = cp.Parameter((n, Hm), name="terminal_set_map")
        d = cp.Parameter(n, name="terminal_set_offset")
        slack = cp.Variable(nonneg=True, name="terminal_slack")
        cons.append(cp.norm(G @ U + d, 2) <= 1 + slack)
        cost += terminal_penalty * slack
    if cert_vertices and cert_form == "interval":
        lo = cp.Parameter(name="cert_lo")
        hi = cp.Parameter(name="cert_hi")
        cons += [U[0] >= lo, U[0] <= hi]
    elif cert_vertices and cert_form == "soc":
        for l in range(cert_vertices):
            T = cp.Parameter((n + m + p, m), name=f"cert_T_{l}")
            c0 = cp.Parameter(n + m + p, name=f"cert_c_{l}")
            cons.append(cp.norm(c0 + T @ U[:m], 2) <= 1.0)
    elif cert_vertices:
        u0 = cp.reshape(U[:m], (m, 1), order="F")
        Rh = cp.Parameter((m, m), name="R_half")
        s0 = cp.Parameter(name="cert_s0")
        ag = cp.Parameter(nonneg=True, name="cert_ag")
        bt = cp.Parameter(nonneg=True, name="cert_beta")
        taus = cp.Variable(cert_vertices, nonneg=True, name="cert_multiplier")
        for l in range(cert_vertices):
            GB = cp.Parameter((n, m), name=f"cert_GB_{l}")
            Gc = cp.Parameter(n, name=f"cert_Gc_{l}")
            top = cp.reshape(s0 - taus[l] * bt, (1, 1), order="F")
            Gx = cp.reshape(Gc, (n, 1), order="F") + GB @ u0
            Ru = Rh @ u0
            if p:
                GD = cp.Parameter((n, p), name=f"cert_GD_{l}")
                zz = (ag + taus[l]) * np.eye(p)
                blk = cp.bmat(
                    [
                        [zz, np.zeros((p, 1)), GD.T, np.zeros((p, m))],
                        [np.zeros((1, p)), top, Gx.T, Ru.T],
                        [GD, Gx, np.eye(n), np.zeros((n, m))],
                        [np.zeros((m, p)), Ru, np.zeros((m, n)), np.eye(m)],
                    ]
                )
            else:  # no neighbours: (*) is the decrease condition at u, no z and no multiplier
                blk = cp.bmat([[top, Gx.T, Ru.T], [Gx, np.eye(n), np.zeros((n, m))], [Ru, np.zeros((m, n)), np.eye(m)]])
            cons.append(0.5 * (blk + blk.T) >> cert_margin * np.eye(blk.shape[0]))
    problem = cp.Problem(cp.Minimize(cost), cons)
    if not problem.is_dpp():
        raise AssertionError("HorizonQP: the problem is not DPP")
    return problem


def prediction_matrices(A: Array, B: Array, H: int) -> tuple[Array, Array, Array]:
    """``Phi`` (Hn, n), ``Gamma`` (Hn, Hm), ``Psi`` (Hn, Hn) with ``X = Phi x_0 + Gamma U + Psi W``.

    ``X = [x_1; ...; x_H]`` for ``x_{k+1} = A x_k + B u_k + w_k``: block ``(k, j)`` of ``Gamma``
    is ``A^(k-j) B`` for ``j <= k`` (rows ``k = 0..H-1`` hold ``x_{k+1}``), of ``Psi`` ``A^(k-j)``.
    """
    n, m = B.shape
    powers = [np.eye(n)]
    for _ in range(H):
        powers.append(A @ powers[-1])
    Phi = np.vstack(powers[1:])
    Gamma = np.zeros((H * n, H * m))
    Psi = np.zeros((H * n, H * n))
    for k in range(H):
        for j in range(k + 1):
            Gamma[k * n : (k + 1) * n, j * m : (j + 1) * m] = powers[k - j] @ B
            Psi[k * n : (k + 1) * n, j * n : (j + 1) * n] = powers[k - j]
    return Phi, Gamma, Psi
