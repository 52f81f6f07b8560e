"""The dense QP path (``agents/denseqp.py``, DAQP) against Clarabel on the cone program it replaces.

Tolerance. Clarabel stops within its gap tolerance of the optimal value, ``1e-8 (1 + |J|)``, and DAQP's active-set
answer is exact up to rounding, so the dense objective must be at most Clarabel's plus that gap (it is the
minimiser; measured: below Clarabel's by up to 1e-6 on the fast preset's QPs). The minimisers then differ by at
most ``sqrt(2 gap / lambda_min(H))`` (strong convexity, ``H >= 2 R``), the bound ``tests/test_qp_condensed.py``
states: 3e-3 of ``||x||`` with the Lasso term. Constraints are compared exactly (an active set lands on them).
Pure: no processes; the eq. 11 cost is written from the states, not from the condensed algebra.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from rdlmpc.agents.denseqp import DenseLassoQP, separable_weights, split_hessian
from rdlmpc.agents.horizon_qp import HorizonQP
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec

CHAIN = discretise(ChainSpec(), 0.1)
UMAX = np.array([4.0])
H = 20
GAP = 1e-8  # Clarabel's relative gap tolerance (its default, SOLVER_SETTINGS)
U_TOL = 3e-3  # of ||x||: tests/test_qp_condensed.py's bound with the Lasso term


def eq11_cost(model, S, P, u, x):
    """Eq. 11-12's objective from the predicted states (identity weights, as built below)."""
    return float(sum(x[k] @ x[k] + u[k] @ u[k] + np.abs(S @ u[k]).sum() for k in range(H)) + x[H] @ P @ x[H])


def test_separable_weights() -> None:
    assert np.array_equal(separable_weights(0.01 * np.eye(2), 2), [0.01, 0.01])
    assert np.array_equal(separable_weights(np.diag([-0.5, 2.0]), 2), [0.5, 2.0])
    assert np.array_equal(separable_weights(np.zeros((1, 1)), 1), [0.0])
    assert separable_weights(np.array([[1.0, 0.1], [0.0, 1.0]]), 2) is None  # not separable: Clarabel
    assert separable_weights(np.ones((1, 2)), 2) is None


def _pair():
    """The chain's middle link's QP twice, one with the dense path off; compiled once per test session."""
    from rdlmpc.agents import reference

    model = CHAIN.nominal[1]
    args = (model, np.eye(2), np.eye(1), 0.01 * np.eye(1), UMAX, H)
    dense, clar = HorizonQP(*args, cache=reference.SHARED_PROBLEMS), HorizonQP(*args, cache=reference.SHARED_PROBLEMS)
    clar._dense = None
    assert dense._dense is not None
    return model, dense, clar


@pytest.mark.timeout(120)
def test_dense_path_is_the_minimiser_clarabel_finds() -> None:
    """Random states of the chain's middle link (terminal weight the Riccati solution, a terminal set that does
    not cut): the same status, an objective at most Clarabel's plus its gap, the bounds held, and the inputs
    within the strong-convexity bound."""
    from scipy.linalg import solve_discrete_are

    model, dense, clar = _pair()
    p = model.D.shape[1]
    P = solve_discrete_are(model.A, model.B, np.eye(2), np.eye(1))
    Q = 1e4 * np.linalg.inv(P)
    rng = np.random.default_rng(5)
    for _ in range(12):
        x = rng.normal(size=2) * 10.0 ** rng.uniform(-2, 0.5)
        z = rng.normal(size=(H, p)) * 0.3 * np.linalg.norm(x)
        a, b = dense.solve(x, z, P, Q), clar.solve(x, z, P, Q)
        assert a.ok and b.ok, (a.status, b.status)
        assert np.all(np.abs(a.u) <= UMAX)
        ja, jb = eq11_cost(model, 0.01 * np.eye(1), P, a.u, a.x), eq11_cost(model, 0.01 * np.eye(1), P, b.u, b.x)
        s2 = float(x @ x)  # the QP's objective is this cost divided by ||x||^2
        assert ja / s2 <= jb / s2 + GAP * (1 + abs(jb / s2)) + 1e-12
        assert np.max(np.abs(a.u - b.u)) <= U_TOL * np.linalg.norm(x)


def test_terminal_set_that_cuts_the_minimiser_off_is_solved_by_clarabel() -> None:
    """A terminal set far smaller than the free minimiser's end state: the relaxation's answer is not the QP's, so
    the answer is Clarabel's, bit for bit."""
    model, dense, clar = _pair()
    p = model.D.shape[1]
    x, z = np.array([0.3, -0.2]), np.full((H, p), 0.05)
    P, Q = 10.0 * np.eye(2), 1e-10 * np.eye(2)
    a, b = dense.solve(x, z, P, Q), clar.solve(x, z, P, Q)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.x, b.x) and a.status == b.status


@pytest.mark.timeout(60)
@pytest.mark.parametrize("weight", [0.0, 0.3])
def test_interval_and_lasso_against_the_same_qp_in_cvxpy(weight) -> None:
    """:class:`DenseLassoQP` alone (the sign split, the interval row) on random small problems against the same
    relaxation written in cvxpy (Clarabel): objective within the gap, the interval held exactly; an interval
    outside the bounds is infeasible."""
    rng = np.random.default_rng(11)
    Hh = 6
    qp = DenseLassoQP(Hh, 1, np.array([weight]), interval=True)
    for _ in range(10):
        L = np.triu(rng.normal(size=(Hh, Hh))) + 2.0 * np.eye(Hh)
        c = rng.normal(size=Hh) * 2.0
        s, um = 10.0 ** rng.uniform(-1, 0), np.array([rng.uniform(0.2, 1.0)])
        lo = rng.uniform(-0.5, 0.2)
        hi = lo + rng.uniform(0.01, 0.5)
        status, U, _ = qp.solve(L, c, s, um, lo, hi)
        u = cp.Variable(Hh)
        obj = cp.sum_squares(L @ u + c) + (weight / s) * cp.norm1(u)
        prob = cp.Problem(cp.Minimize(obj), [cp.abs(u) <= um[0], u[0] >= lo, u[0] <= hi])
        prob.solve(solver=cp.CLARABEL)
        if prob.status == "infeasible":
            assert status == "infeasible"
            continue
        assert status == "optimal"
        j = float(np.sum((L @ U + c) ** 2) + weight / s * np.abs(U).sum())
        assert j <= prob.value + GAP * (1 + abs(prob.value)) + 1e-12
        assert lo <= U[0] <= hi and np.all(np.abs(U) <= um[0])  # exact: projected onto them (agents/denseqp.py)
    assert qp.solve(np.eye(Hh), np.ones(Hh), 1.0, np.array([0.5]), 0.6, 0.7)[0] == "infeasible"


def _random_qps(rng, Hh: int, n_l: int, per_l: int):
    """``per_l`` linear terms and intervals for each of ``n_l`` factors ``L``: QPs that share a Hessian, as the
    steps of one certificate do."""
    out = []
    for _ in range(n_l):
        L = np.triu(rng.normal(size=(Hh, Hh))) + 2.0 * np.eye(Hh)
        for _ in range(per_l):
            lo = rng.uniform(-0.5, 0.2)
            out.append((L, rng.normal(size=Hh) * 2.0, 10.0 ** rng.uniform(-1, 0), np.array([0.8]), lo, lo + 0.4))
    return out


@pytest.mark.timeout(60)
@pytest.mark.parametrize("weight", [0.0, 0.3])
def test_a_solve_is_a_function_of_its_data_alone(weight) -> None:
    """The workspace kept per ``L`` carries nothing from one solve to the next: the same QPs solved in order, in a
    shuffled order by one instance, and each by a fresh instance give the same bits (exact equality: the
    reference loop and a node solve the same QPs after different histories)."""
    rng = np.random.default_rng(3)
    qps = _random_qps(rng, 6, 3, 6)
    one = DenseLassoQP(6, 1, np.array([weight]), interval=True)
    ordered = [one.solve(*q) for q in qps]
    shuffled = [None] * len(qps)
    for i in rng.permutation(len(qps)):
        shuffled[i] = one.solve(*qps[i])
    fresh = [DenseLassoQP(6, 1, np.array([weight]), interval=True).solve(*q) for q in qps]
    assert all(a[0] == "optimal" for a in ordered)
    for a, b, c in zip(ordered, shuffled, fresh, strict=True):
        assert a[0] == b[0] == c[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[1], c[1])


def test_split_hessian_is_positive_definite_and_a_singular_cost_is_refused() -> None:
    """The split's smallest eigenvalue is ``min(mu, 2 lambda_min - mu) = lambda_min`` at the default ``mu``
    (``p'(Hq - mu/2) p + mu/2 |q|^2``; by eigenvalues, to LAPACK's rounding, 1e-12 of ``lambda_max``); a singular
    ``L`` is refused (Clarabel then solves the QP), with and without the Lasso term."""
    rng = np.random.default_rng(8)
    L = np.triu(rng.normal(size=(5, 5))) + 2.0 * np.eye(5)
    Hq = 2.0 * L.T @ L
    lam = np.linalg.eigvalsh(Hq)
    ev = np.linalg.eigvalsh(split_hessian(Hq))
    assert abs(ev[0] - lam[0]) <= 1e-12 * lam[-1]
    ev = np.linalg.eigvalsh(split_hessian(Hq, 0.5 * lam[0]))  # mu below lambda_min: mu itself
    assert abs(ev[0] - 0.5 * lam[0]) <= 1e-12 * lam[-1]
    assert split_hessian(np.zeros((3, 3))) is None
    for weight in (0.0, 0.3):
        qp = DenseLassoQP(3, 1, np.array([weight]), interval=True)
        status, U, _ = qp.solve(np.zeros((3, 3)), np.ones(3), 1.0, np.array([0.5]), -0.1, 0.1)
        assert status.startswith("solver_error") and U is None


@pytest.mark.timeout(60)
def test_the_callers_floor_sets_mu_and_a_false_floor_falls_back() -> None:
    """A floor that holds (``L'L >= I``: ``L = 1.7 I`` plus a triangle of small entries, checked by eigenvalues) and one
    that does not (``1e3``: DAQP finds that split indefinite, so ``mu`` comes from ``lambda_min``, the default's, the
    same bits) both give the minimiser of the default ``mu``. Tolerance: every ``mu`` in ``(0, 2 lambda_min)``
    has the same exact minimiser, so the answers differ by the active-set solves' rounding: ``1e-13`` relative
    times the split's condition number (below 1e3 on these problems), 1e-10."""
    rng = np.random.default_rng(4)
    qps = _random_qps(rng, 6, 2, 4)
    qps = [(np.triu(0.1 * q[0]) + 1.5 * np.eye(6), *q[1:]) for q in qps]
    assert all(np.linalg.eigvalsh(q[0].T @ q[0])[0] >= 1.0 for q in qps)
    base = DenseLassoQP(6, 1, np.array([0.3]), interval=True)
    held = DenseLassoQP(6, 1, np.array([0.3]), interval=True, floor=1.0)
    false = DenseLassoQP(6, 1, np.array([0.3]), interval=True, floor=1e3)
    for q in qps:
        a, b, c = base.solve(*q), held.solve(*q), false.solve(*q)
        assert a[0] == b[0] == c[0] == "optimal"
        assert np.max(np.abs(a[1] - b[1])) <= 1e-10 and np.array_equal(a[1], c[1])
