"""Tests of the per-agent LMI (eq. 20, math notes section 2) and the centralized KBM LMI (C-MPC).

Every certificate is checked here with numpy at the returned values, on blocks rebuilt in this
file from the math notes (not with :func:`lmi_blocks` / :func:`kbm_blocks`), and by simulating the
guarantees (invariance, decrease (*), input bound) on sampled points at every vertex.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from rdlmpc.agents.cmpc import CentralizedMPC
from rdlmpc.agents.lmi import AgentLMI
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec

TS = 0.1
UMAX = np.array([4.0])
CHAIN = discretise(ChainSpec(), TS)

# (agent, x_hat, z_hat): the paper's initial state, and a large one where the input bound binds.
CASES = [
    (1, np.array([0.1, 0.0]), np.array([0.1, 0.0, 0.1, 0.0])),
    (0, np.array([0.1, 0.0]), np.array([0.1, 0.0])),
    (1, np.array([1.05, -0.56]), np.array([0.84, 0.21, -0.7, 0.35])),  # 0.7 x a point that is infeasible
]
AB = 0.1  # alpha * beta


def _beta(z):
    return 2.0 * float(z @ z)  # the controller's "predicted" rule with margin 2


def _my_blocks(verts, Q, Y, K, g, x, alpha, ab, beta, rho, lam=0.0, E=None):
    """Eq. 20 as written in the math notes (M = I, R = 1), in whatever consistent coordinates.

    The first block is the containment of ``{x + E w : ||w|| <= 1}`` in ``{x : x'Q^-1 x <= 1}`` with
    multiplier ``lam`` (docs/modelling.md); with ``E = 0`` it is the notes' ``[[1, x'], [x, Q]]``
    bordered by ``lam I``.
    """
    n, p, m = 2, K.shape[1], 1
    Z = np.zeros
    E = Z((n, n)) if E is None else E
    out = {
        "x_in_ellipsoid": np.block(
            [[np.full((1, 1), 1.0 - lam), Z((1, n)), x[None, :]], [Z((n, 1)), lam * np.eye(n), E.T], [x[:, None], E, Q]]
        )
    }
    for l, v in enumerate(verts):
        V = v.A @ Q + v.B @ Y
        N = v.D + v.B @ K
        out[f"vertex_{l}"] = np.block(
            [
                [(1 - ab) * Q, Z((n, p)), V.T, Y.T, Q],
                [Z((p, n)), alpha * np.eye(p), N.T, K.T, Z((p, n))],
                [V, N, Q, Z((n, m)), Z((n, n))],
                [Y, K, Z((m, n)), g * np.eye(m), Z((m, n))],
                [Q, Z((n, p)), Z((n, n)), Z((n, m)), g * np.eye(n)],
            ]
        )
    r2 = np.sqrt(2)
    # The notes' input LMI [[rho, r2 Y, r2 K], ...] after the congruence diag(rho^-1/2, I, I), which is
    # how the controller imposes it (its data stay O(1) at any ||x||); same PSD-ness, other eigenvalues.
    D = np.diag(1 / np.sqrt(rho))
    out["input"] = np.block(
        [
            [np.eye(m), r2 * D @ Y, r2 * D @ K],
            [r2 * (D @ Y).T, Q, Z((n, p))],
            [r2 * (D @ K).T, Z((p, n)), np.eye(p) / beta],
        ]
    )
    return out


def _notes_input_block(Q, Y, K, beta, rho):
    """The input LMI exactly as printed in the math notes (rho = diag(u_max^2))."""
    n, p = 2, K.shape[1]
    r2 = np.sqrt(2)
    return np.block(
        [
            [np.diag(rho), r2 * Y, r2 * K],
            [r2 * Y.T, Q, np.zeros((n, p))],
            [r2 * K.T, np.zeros((p, n)), np.eye(p) / beta],
        ]
    )


def _min_eigs(blocks):
    return {k: float(np.linalg.eigvalsh(0.5 * (b + b.T)).min()) for k, b in blocks.items()}


@pytest.fixture(scope="module")
def lmis():
    return {i: AgentLMI(CHAIN.vertices[i], np.eye(2), np.eye(1), UMAX) for i in range(3)}


@pytest.fixture(scope="module")
def solved(lmis):
    out = []
    for i, x, z in CASES:
        sol = lmis[i].solve(x, AB, _beta(z))
        out.append((i, x, z, sol))
    return out


def test_problems_are_dpp() -> None:
    """Every formulation is DPP (so it is canonicalised once); the builders also assert it."""
    from rdlmpc.agents.lmiproblem import lmi_problem
    from rdlmpc.agents.qpproblem import qp_problem

    for p in (2, 4):  # an end link and a middle link
        assert lmi_problem(2, 1, p, 2, 1e-4, 1e-7).is_dpp()
    for lasso, terminal in ((True, True), (False, False)):
        assert qp_problem(2, 1, 1, 20, lasso, terminal, 1e4).is_dpp()
    assert CentralizedMPC(CHAIN).problem.is_dpp()


@pytest.mark.timeout(60)
def test_certificate_blocks_psd(solved) -> None:
    """Every block rebuilt from the notes has min eigenvalue >= -1e-7 at the returned values.

    Checked in the normalised coordinates the solver works in (x / s, s = ||x||: blocks of order one),
    where the solver imposes >= 1e-7 I and Clarabel's feasibility tolerance is ~1e-8; -1e-7 is the
    controller's cert_tol. Also in original coordinates after the congruence
    diag(s^-1 I, s I, s^-1 I, s^-1 I, s^-1 I), which must give the same sign pattern.
    """
    for i, x, z, sol in solved:
        assert sol.ok and sol.solver_status == "optimal"
        s = np.linalg.norm(x)
        beta_n = sol.beta / s**2
        blocks = _my_blocks(
            CHAIN.vertices[i],
            sol.Q / s**2,
            sol.Y / s**2,
            sol.K,
            sol.gamma / s**2,
            x / s,
            AB / beta_n,
            AB,
            beta_n,
            (UMAX / s) ** 2,
            sol.containment_multiplier,
        )
        eig = _min_eigs(blocks)
        assert min(eig.values()) >= -1e-7, eig
        # and the notes' unscaled input block is PSD too (congruence keeps the inertia; 1e-7 relative)
        raw = _notes_input_block(sol.Q / s**2, sol.Y / s**2, sol.K, beta_n, (UMAX / s) ** 2)
        assert np.linalg.eigvalsh(raw).min() >= -1e-7 * np.abs(raw).max()
        # recorded eigenvalues agree with ours (same quantity, 1e-9: eigvalsh round-off on O(1..1e3) blocks); the
        # input bound is recorded as its exact slack 1 - (max_ellipsoid |F x| + sqrt(beta) ||K||) / u_max, which
        # the block above (Young at theta = 1) implies: recomputed here from F = Y Q^-1 (original coordinates)
        F = np.linalg.solve(sol.Q.T, sol.Y.T).T
        slack = 1.0 - (np.sqrt((F @ sol.Q @ F.T).item()) + np.sqrt(sol.beta) * np.linalg.norm(sol.K)) / UMAX[0]
        assert slack >= 0.0
        want = [e for k, e in eig.items() if k != "input"] + [slack]
        np.testing.assert_allclose(sorted(sol.lmi_min_eig), sorted(want), rtol=0, atol=1e-9)
        # the certificate's P = gamma Q^-1 bounds V(x) <= gamma: x'Q^-1 x <= 1 (+1e-7, solver tolerance)
        assert x @ np.linalg.solve(sol.Q, x) <= 1 + 1e-7


@pytest.mark.timeout(60)
def test_scaling_is_exact(lmis) -> None:
    """Solving at x and at 1e-4 x (beta * 1e-8, u_max * 1e-4) gives the same F and K and gamma * 1e-8.

    The normalised problems are the same up to float64 round-off, so Clarabel's answers agree to its
    tolerance (~1e-8 on O(1) values); 1e-5 relative leaves room for the division F = Y Q^-1.
    """
    i, x, z = CASES[0]
    a = lmis[i].solve(x, AB, _beta(z))
    small = AgentLMI(CHAIN.vertices[i], np.eye(2), np.eye(1), UMAX * 1e-4)
    b = small.solve(1e-4 * x, AB, 1e-8 * _beta(z))
    assert a.ok and b.ok
    np.testing.assert_allclose(b.F, a.F, rtol=1e-5)
    np.testing.assert_allclose(b.K, a.K, rtol=1e-5, atol=1e-9)
    assert abs(b.gamma - 1e-8 * a.gamma) <= 1e-5 * 1e-8 * a.gamma
    np.testing.assert_allclose(b.Q, 1e-8 * a.Q, rtol=1e-5)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.timeout(60)
def test_small_state_is_certified(lmis) -> None:
    i, x, z = CASES[0]
    sol = lmis[i].solve(1e-4 * x, AB, 1e-8 * _beta(z))
    assert sol.ok, sol.solver_status


def _boundary_points(Q, n_pts, rng):
    """Points with x' Q^-1 x = 1 exactly (up to round-off)."""
    Lc = np.linalg.cholesky(Q)
    d = rng.normal(size=(n_pts, Q.shape[0]))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d @ Lc.T


def _ball_points(beta, p, n_pts, rng):
    """z with ||z||^2 <= beta: half on the sphere, half inside, plus 0."""
    d = rng.normal(size=(n_pts, p))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.sqrt(beta) * np.where(np.arange(n_pts) % 2 == 0, 1.0, rng.uniform(0, 1, n_pts))
    return np.vstack([d * r[:, None], np.zeros((1, p))])


@pytest.mark.timeout(60)
def test_ellipsoid_invariance_and_decrease(solved) -> None:
    """x on the boundary of {x' Q^-1 x <= 1}, ||z||^2 <= beta, u = F x + K z, at BOTH vertices:

    * x+ stays inside: x+' Q^-1 x+ <= 1 + 1e-7 (1e-7: the certificate tolerance);
    * (*): V(x+) - V(x) <= -(x'x + u'u) + alpha (gamma ||z||^2 - beta V(x)), V = gamma x'Q^-1 x, up to
      1e-6 gamma (the LMI's -1e-7 slack times the block's scale, gamma ~ O(1..10) normalised).
    """
    rng = np.random.default_rng(0)
    for i, x0, z0, sol in solved:
        Qi = np.linalg.inv(sol.Q)
        g, F, K, a, b = sol.gamma, sol.F, sol.K, sol.alpha, sol.beta
        xs = _boundary_points(sol.Q, 200, rng)
        zs = _ball_points(b, K.shape[1], 200, rng)
        worst_inside = -np.inf
        for v in CHAIN.vertices[i]:
            for x, z in zip(xs, zs):
                u = F @ x + K @ z
                xp = v.A @ x + v.B @ u + v.D @ z
                V, Vp = g * x @ Qi @ x, g * xp @ Qi @ xp
                worst_inside = max(worst_inside, xp @ Qi @ xp)
                rhs = -(x @ x + u @ u) + a * (g * z @ z - b * V)
                assert Vp - V <= rhs + 1e-6 * g
        assert worst_inside <= 1 + 1e-7
        assert worst_inside > 0.05  # the samples are not trivially deep inside


@pytest.mark.timeout(60)
def test_input_bound_inside_ellipsoid(solved) -> None:
    """|F x + K z| <= u_max for x' Q^-1 x <= 1 and ||z||^2 <= beta.

    Analytic worst case sqrt(F Q F') + sqrt(beta) ||K|| (attained by aligning x and z), and on samples;
    tolerance 1e-6 relative (LMI slack 1e-7 in normalised units). The large case must actually use
    the bound (measured worst case 3.9998: > 0.99 u_max), else the test would not exercise it.
    """
    rng = np.random.default_rng(1)
    worst_by_case = []
    for i, x0, z0, sol in solved:
        F, K, Q, b = sol.F, sol.K, sol.Q, sol.beta
        worst = float(np.sqrt(F @ Q @ F.T)[0, 0] + np.sqrt(b) * np.linalg.norm(K))
        worst_by_case.append(worst)
        assert worst <= UMAX[0] * (1 + 1e-6)
        xs = _boundary_points(Q, 300, rng)  # |F x| is largest on the boundary
        zs = _ball_points(b, K.shape[1], 299, rng)
        u = xs @ F.T + zs @ K.T
        assert np.abs(u).max() <= UMAX[0] * (1 + 1e-6)
    assert worst_by_case[-1] > 0.99 * UMAX[0]


# -- centralized KBM ---------------------------------------------------------------
@pytest.fixture(scope="module")
def kbm():
    c = CentralizedMPC(CHAIN)
    x = np.array([0.1, 0.0] * 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = c.step(0, x)
    return c, x, d


@pytest.mark.timeout(60)
def test_kbm_certificate_blocks(kbm) -> None:
    """KBM blocks rebuilt here (normalised coordinates, as solved) at the 8 vertices: min eig >= -1e-7."""
    c, x, d = kbm
    cert = d.certificate
    assert cert.status == "optimal" and not cert.fallback
    s = np.linalg.norm(x)
    Qn, Yn, Xn, gn = c.Q.value, c.Y.value, c.X.value, float(c.gamma.value)
    n, m = 6, 3
    Z = np.zeros
    blocks = [np.block([[np.ones((1, 1)), (x / s)[None, :]], [(x / s)[:, None], Qn]])]
    verts = CHAIN.whole_vertices()
    assert len(verts) == 8
    for Phi, Gam in verts:
        V = Phi @ Qn + Gam @ Yn
        blocks.append(
            np.block(
                [
                    [Qn, V.T, Qn, Yn.T],
                    [V, Qn, Z((n, n)), Z((n, m))],
                    [Qn, Z((n, n)), gn * np.eye(n), Z((n, m))],
                    [Yn, Z((m, n)), Z((m, n)), gn * np.eye(m)],
                ]
            )
        )
    # Input LMI as imposed: after the congruence diag(1/u_max, I) (normalised u_max = UMAX / s),
    # X is the scaled X~ = D X D with X~_hh <= 1; the notes' unscaled form follows by congruence.
    D = np.diag(s / np.full(m, UMAX[0]))
    blocks.append(np.block([[Xn, D @ Yn], [(D @ Yn).T, Qn]]))
    eig = [np.linalg.eigvalsh(0.5 * (b + b.T)).min() for b in blocks]
    assert min(eig) >= -1e-7
    assert np.all(np.diag(Xn) <= 1 + 1e-7)
    Dinv = np.linalg.inv(D)
    raw = np.block([[Dinv @ Xn @ Dinv, Yn], [Yn.T, Qn]])  # [[X, Y], [Y', Q]] with X_hh <= (u_max/s)^2
    assert np.linalg.eigvalsh(0.5 * (raw + raw.T)).min() >= -1e-7 * np.abs(raw).max()
    np.testing.assert_allclose(cert.F, np.linalg.solve(Qn.T, Yn.T).T, rtol=1e-12)
    np.testing.assert_allclose(cert.Q, 0.5 * (Qn + Qn.T) * s**2, rtol=1e-12)


@pytest.mark.timeout(60)
def test_kbm_invariance_and_input_bound(kbm) -> None:
    """u = F x on the boundary of {x' Q^-1 x <= 1}: x+ inside at all 8 vertices (tol 1e-7), and
    |u_h| <= u_max inside the ellipsoid (analytic max sqrt(F_h Q F_h'), tol 1e-6 relative)."""
    c, x0, d = kbm
    Q, F, g = d.certificate.Q, d.certificate.F, d.certificate.gamma
    Qi = np.linalg.inv(Q)
    rng = np.random.default_rng(2)
    xs = _boundary_points(Q, 500, rng)
    worst = 0.0
    for Phi, Gam in CHAIN.whole_vertices():
        xp = xs @ (Phi + Gam @ F).T
        vals = np.einsum("ij,jk,ik->i", xp, Qi, xp)
        worst = max(worst, vals.max())
        # KBM decrease: V(x+) - V(x) <= -(x'x + u'u), V = gamma x'Q^-1 x (tol 1e-6 gamma)
        u = xs @ F.T
        assert np.all(g * vals - g <= -(np.sum(xs**2, 1) + np.sum(u**2, 1)) + 1e-6 * g)
    assert 0.05 < worst <= 1 + 1e-7
    umax_in = np.sqrt(np.einsum("hi,ij,hj->h", F, Q, F))
    assert np.all(umax_in <= 4.0 * (1 + 1e-6))
    assert np.abs(xs @ F.T).max() <= 4.0 * (1 + 1e-6)
    assert x0 @ Qi @ x0 <= 1 + 1e-7


@pytest.mark.timeout(60)
def test_error_ellipsoid_inside_certified_set(lmis) -> None:
    """With an error shape E the certified ellipsoid contains {x + E w : ||w|| <= 1}.

    Checked geometrically, not by solver status: the farthest point of the error ellipsoid in Q's
    metric, max_w ||Q^-1/2 (x + E w)||, is found by sampling 20,000 directions on the unit circle
    (the maximum of a convex function over the ball is on its boundary); it must be <= 1 + 1e-6
    (the solver imposes the block >= 1e-7 I on O(1) data; 1e-6 leaves room for the sampling, whose
    angular step 3e-4 changes a smooth maximum by ~5e-8 relative). The containment block rebuilt from
    docs/modelling.md has min eigenvalue >= -1e-7 at the returned (Q, lam).
    """
    i, x, z = CASES[0]
    E = np.array([[0.02, 0.0], [0.01, 0.015]])
    sol = lmis[i].solve(x, AB, _beta(z), E)
    assert sol.ok and sol.containment_multiplier > 0
    s = np.linalg.norm(x)
    blk = _my_blocks(
        CHAIN.vertices[i],
        sol.Q / s**2,
        sol.Y / s**2,
        sol.K,
        sol.gamma / s**2,
        x / s,
        AB * s**2 / sol.beta,
        AB,
        sol.beta / s**2,
        (UMAX / s) ** 2,
        sol.containment_multiplier,
        E / s,
    )["x_in_ellipsoid"]
    assert np.linalg.eigvalsh(blk).min() >= -1e-7
    t = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    pts = x[:, None] + E @ np.vstack([np.cos(t), np.sin(t)])
    far = np.sqrt(np.max(np.einsum("ik,ij,jk->k", pts, np.linalg.inv(sol.Q), pts)))
    assert far <= 1 + 1e-6
    # and without E the set is the tight one at x: strictly smaller gamma than with the error inside
    bare = lmis[i].solve(x, AB, _beta(z))
    assert bare.ok and bare.gamma < sol.gamma
