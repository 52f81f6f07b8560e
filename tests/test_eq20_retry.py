"""Eq. 20 solved again with K = 0 when no point of the kappa grid certifies with feed-forward
(``docs/modelling.md``, "When no certificate exists at Young's theta: K = 0").

The case below (one agent of the chain's shape, two vertices, one neighbour of two states) was found by a
random search: with feed-forward and Young's theta = 1 (the first solve) no kappa of the grid certifies,
with K = 0 some do. The certificate the controller returns is checked here with numpy at its values: the
blocks of eq. 20 rebuilt from the math notes by eigenvalues, and the guarantees on sampled points.
"""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.agents.rdlmpc import RDLMPCController
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.plant.discrete import AgentModel

A0 = np.array([[1.0, 0.1], [0.03182650929449099, 0.8419643996111608]])
DA = np.array([[0.0, 0.0], [0.039684265151939624, 0.0]])
B = np.array([[0.0], [0.09888292924196194]])
D = np.array([[0.0, 0.0], [0.04929672981750204, 0.027511442341849282]])
U_MAX = np.array([1.0506787161981286])
X = np.array([0.9317241218604253, 0.0])
BETA = 0.269848727740422
C = np.array([[1.0, 0.0]])
VERTICES = tuple(AgentModel(A0 + s * DA, B, D, C, (1,), (2,)) for s in (-1.0, 1.0))
#: the controller's acceptance (RDLMPCParams.cert_tol): lambda_min >= -1e-7 max(1, max |entry|), in the
#: normalised coordinates it solves in (x / ||x||); the congruence back to these coordinates is by
#: ||x|| = 0.93, so the same tolerance with a factor 2 of room
TOL = 2e-7
#: sampled guarantees: the solver's accuracy (1e-8 relative) on terms of order gamma, with room
SAMPLE_RTOL = 1e-6


@pytest.fixture(scope="module")
def solved():
    ctrl = RDLMPCController(
        AgentModel(A0, B, D, C, (1,), (2,)), VERTICES, U_MAX, RDLMPCParams(confidence=0.0, horizon=0)
    )
    sols, best = ctrl._solve_eq20(X, BETA, None)
    return ctrl, sols, best


def test_without_feedforward_the_grid_has_no_certificate_and_with_k_zero_it_has(solved) -> None:
    ctrl, sols, best = solved
    grid = ctrl.params.alpha_search
    assert len(sols) == 2 * len(grid)
    assert not any(s.ok for s in sols[: len(grid)])  # the premise: Young's form at theta = 1 certifies nothing
    assert best is not None and best.ok
    assert np.array_equal(best.K, np.zeros((1, 2)))


def test_after_a_k_zero_certificate_the_next_solve_takes_at_most_two_solves(solved) -> None:
    ctrl, _, best = solved
    ctrl.last = best  # what the step keeps
    sols, again = ctrl._solve_eq20(X, BETA, None)
    assert len(sols) <= 2 and again is not None and again.ok  # the kept kappa: feed-forward, then K = 0


def _min_eig(b: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(0.5 * (b + b.T)).min())


def test_the_k_zero_certificate_passes_the_blocks_of_eq20_by_eigenvalues(solved) -> None:
    _, _, c = solved
    Q, Y, g, a, beta = c.Q, c.Y, c.gamma, c.alpha, c.beta
    n, p, m = 2, 2, 1
    Z = np.zeros
    blocks = [np.block([[np.ones((1, 1)), X[None, :]], [X[:, None], Q]])]
    for v in VERTICES:
        V = v.A @ Q + v.B @ Y
        blocks.append(
            np.block(
                [
                    [(1 - a * beta) * Q, Z((n, p)), V.T, Y.T, Q],
                    [Z((p, n)), a * np.eye(p), v.D.T, Z((p, m)), Z((p, n))],
                    [V, v.D, Q, Z((n, m)), Z((n, n))],
                    [Y, Z((m, p)), Z((m, n)), g * np.eye(m), Z((m, n))],
                    [Q, Z((n, p)), Z((n, n)), Z((n, m)), g * np.eye(n)],
                ]
            )
        )
    blocks.append(np.block([[U_MAX[:, None] ** 2, Y], [Y.T, Q]]))  # KBM's input block, K = 0
    for b in blocks:
        assert _min_eig(b) >= -TOL * max(1.0, float(np.abs(b).max()))


def test_the_k_zero_certificate_keeps_its_guarantees_on_sampled_points(solved) -> None:
    _, _, c = solved
    rng = np.random.default_rng(1)
    P = c.gamma * np.linalg.inv(c.Q)
    L = np.linalg.cholesky(c.Q)
    for _ in range(300):
        w = rng.normal(size=2)
        x = L @ (w / np.linalg.norm(w)) * rng.uniform(0.0, 1.0) ** 0.5  # in {x' Q^-1 x <= 1}
        z = rng.normal(size=2)
        z *= np.sqrt(BETA) * rng.uniform(0.0, 1.0) ** 0.5 / np.linalg.norm(z)
        u = c.F @ x
        assert abs(u[0]) <= U_MAX[0] * (1 + SAMPLE_RTOL)
        for v in VERTICES:
            xp = v.A @ x + v.B @ u + v.D @ z
            lhs = xp @ P @ xp - x @ P @ x + x @ x + u @ u
            rhs = c.alpha * (c.gamma * z @ z - c.beta * x @ P @ x)
            assert lhs <= rhs + SAMPLE_RTOL * c.gamma


def test_a_refusal_after_solver_failures_says_that_nothing_was_proven() -> None:
    from rdlmpc.agents.feasibility import Infeasible

    failed = Infeasible("agent 'g2'", "solver solver_error", (), ("u_max", "x0")).message()
    proven = Infeasible("agent 'g2'", "solver infeasible", (), ("u_max", "x0")).message()
    assert "the solver failed numerically" in failed and "none is proven not to exist" in failed
    assert "failed numerically" not in proven and "no quadratic Lyapunov function" in proven


def test_with_no_solve_budget_left_the_grid_stops_after_its_first_solve(solved) -> None:
    """``solve_budget`` (real time): the solves after the first stop once those made took the budget; 0 leaves
    only the first, whatever the solver's times (no clock in the test). The rest are counted, and the grid in
    full (``inf``) is the run without a budget."""
    ctrl, sols_all, _ = solved
    ctrl.last = None
    sols, best = ctrl._solve_eq20(X, BETA, None, 0.0)
    assert len(sols) == 1 and best is None  # the premise of the module: the first point certifies nothing
    assert ctrl._cut == len(sols_all) - 1
    sols, best = ctrl._solve_eq20(X, BETA, None, float("inf"))
    assert len(sols) == len(sols_all) and ctrl._cut == 0 and best is not None and best.ok
    assert np.array_equal(best.Q, solved[2].Q)  # the same solve as without a budget: Clarabel is deterministic
