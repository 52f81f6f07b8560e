"""The condensed Lasso QP (``agents/horizon_qp.py``) against eq. 11-12 transcribed with the states.

The oracle below is written from the paper's QP directly (states as variables, dynamics as
equality constraints), not from the condensed algebra, and solved through cvxpy with Clarabel.

Tolerance. Both problems are strongly convex in the inputs: in the normalised units of the QP
the Hessian is ``>= R = I``. Each solve stops within Clarabel's gap tolerance of the optimal
value, ``eps = 1e-8 (1 + |J|)`` with ``|J| <~ 100``. Strong convexity turns a value gap
``eps`` into ``||u - u*|| <= sqrt(2 eps)``, so two solves differ by at most
``2 sqrt(2e-6) ~ 3e-3`` (times ``||x||``, undoing the normalisation).
- With the l1 term the solvers do come within an order of magnitude of the bound: both the old
  QP with states and the condensed one differ from this oracle by up to 3.8e-4.
- Without it the problem is smooth, and the interior-point method converges far past its
  tolerance. Measured: <= 8e-10; the bound used is 1e-6.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from rdlmpc.agents.horizon_qp import HorizonQP
from rdlmpc.agents.lmi import AgentLMI
from rdlmpc.agents.qpproblem import prediction_matrices
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec

CHAIN = discretise(ChainSpec(), 0.1)
UMAX = np.array([4.0])
H = 20
TOL = {0.0: 1e-6, 0.01: 3e-3}  # by Lasso weight S (module docstring)


def oracle(model, M, R, S, u_max, x0, z, P, Q, terminal_penalty=1e4):
    """Eq. 11-12 with the states as variables (original coordinates; the l1 term as printed)."""
    n, m = model.B.shape
    u = cp.Variable((H, m))
    x = cp.Variable((H + 1, n))
    cons = [x[0] == x0]
    cost = 0
    for k in range(H):
        cons += [x[k + 1] == model.A @ x[k] + model.B @ u[k] + model.D @ z[k], cp.abs(u[k]) <= u_max]
        cost += cp.quad_form(x[k], M) + cp.quad_form(u[k], R) + cp.norm1(S @ u[k])
    cost += cp.quad_form(x[H], 0.5 * (P + P.T))
    slack = cp.Variable(nonneg=True)
    if Q is not None:
        # x' Q^-1 x <= 1 softened; in the normalised units of the QP the penalty is w_T / s^2 * s^2
        Li = np.linalg.cholesky(np.linalg.inv(0.5 * (Q + Q.T))).T
        cons.append(cp.norm(Li @ x[H], 2) <= 1 + slack)
        s = float(np.linalg.norm(x0))
        cost += terminal_penalty * s**2 * slack  # the QP divides its objective by s^2
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL)
    return u.value, x.value


def test_prediction_matrices_reproduce_the_recursion() -> None:
    """X = Phi x0 + Gamma U + Psi W against stepping x+ = A x + B u + w (float64, 1e-12)."""
    model = CHAIN.nominal[1]
    rng = np.random.default_rng(3)
    Phi, Gamma, Psi = prediction_matrices(model.A, model.B, H)
    x0, U, W = rng.normal(size=2), rng.normal(size=H), rng.normal(size=2 * H)
    x, rows = x0, []
    for k in range(H):
        x = model.A @ x + model.B @ U[k : k + 1] + W[2 * k : 2 * k + 2]
        rows.append(x)
    np.testing.assert_allclose(Phi @ x0 + Gamma @ U + Psi @ W, np.concatenate(rows), rtol=1e-12, atol=1e-12)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("i", [0, 1])
@pytest.mark.parametrize("S", [0.0, 0.01])
def test_condensed_qp_equals_the_qp_with_states(i, S) -> None:
    model = CHAIN.nominal[i]
    p = model.D.shape[1]
    lmi = AgentLMI(CHAIN.vertices[i], np.eye(2), np.eye(1), UMAX)
    qp = HorizonQP(model, np.eye(2), np.eye(1), S * np.eye(1), UMAX, H)
    rng = np.random.default_rng(10 + i)
    worst, n_cases = 0.0, 0
    for _ in range(8):
        x = rng.normal(size=2) * 10.0 ** rng.uniform(-2, 0)
        z = rng.normal(size=(H, p)) * 0.3 * np.linalg.norm(x)
        sol = lmi.solve(x, 0.1, max(2.0 * float(np.max(np.sum(z**2, axis=1))), 0.01 * float(x @ x)))
        if not sol.ok:  # random interaction bounds can make eq. 20 infeasible: no terminal data then
            continue
        n_cases += 1
        P = sol.gamma * np.linalg.inv(sol.Q)
        got = qp.solve(x, z, P, sol.Q)
        assert got.ok, got.status
        u_ref, x_ref = oracle(model, np.eye(2), np.eye(1), S * np.eye(1), UMAX, x, z, P, sol.Q)
        scale = float(np.linalg.norm(x))  # the QP is solved on x / ||x||: compare at that scale
        worst = max(worst, float(np.max(np.abs(got.u - u_ref))) / scale)
        assert np.max(np.abs(got.u - u_ref)) <= TOL[S] * scale
        # x_{k+1} - x'_{k+1} = sum A^(k-j) B (u_j - u'_j): at most ~H * max|A^j B| * |du| (~5 here)
        assert np.max(np.abs(got.x - x_ref)) <= 10 * TOL[S] * scale
        np.testing.assert_allclose(got.x[0], x, rtol=0, atol=1e-15 * scale)
    assert n_cases >= 5
    print(f"link {i}, S = {S}: worst |u - u_oracle| / ||x|| = {worst:.2e} over {n_cases} states")


def test_condensed_qp_without_terminal_set() -> None:
    """D-MPC's use (no terminal set, fixed P)."""
    from scipy.linalg import solve_discrete_are

    model = CHAIN.nominal[1]
    P = solve_discrete_are(model.A, model.B, np.eye(2), np.eye(1))
    qp = HorizonQP(model, np.eye(2), np.eye(1), np.zeros((1, 1)), UMAX, H, terminal_set=False)
    x, z = np.array([0.3, -0.1]), np.full((H, 4), 0.05)
    got = qp.solve(x, z, P)
    u_ref, _ = oracle(model, np.eye(2), np.eye(1), np.zeros((1, 1)), UMAX, x, z, P, None)
    assert got.ok and np.max(np.abs(got.u - u_ref)) <= TOL[0.0] * np.linalg.norm(x)
