"""Tests of the controllers: RD-LMPC (LMI law, QP, fallback), D-MPC and the shared horizon QP."""

from __future__ import annotations

import numpy as np
import pytest

import rdlmpc.agents.cmpc as cmpc_mod
import rdlmpc.agents.rdlmpc as rd_mod
from rdlmpc.agents.base import LMICertificate, LocalObservation, saturate
from rdlmpc.agents.dmpc import DistributedMPC
from rdlmpc.agents.horizon_qp import HorizonQP
from rdlmpc.agents.lmi import AgentLMI
from rdlmpc.agents.rdlmpc import RDLMPCController
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.plant import Scenario
from rdlmpc.plant.uncertainty import UncertaintySpec

TS = 0.1
UMAX = np.array([4.0])
CHAIN = discretise(ChainSpec(), TS)


def _ctrl(i=1, **kw):
    return RDLMPCController(CHAIN.nominal[i], CHAIN.vertices[i], UMAX, RDLMPCParams(**kw))


def _obs(k, x, z):
    return LocalObservation(k=k, x_hat=np.asarray(x, float), z_hat=np.asarray(z, float))


@pytest.mark.timeout(60)
def test_pure_lmi_law() -> None:
    """horizon = 0, S = 0: u = sat(F x + K z) of the returned certificate (float64 round-off, 1e-12)."""
    c = _ctrl(horizon=0, S=0.0)
    assert c.qp is None
    for k, (x, z) in enumerate(
        [
            ([0.1, 0.0], [0.1, 0.0, 0.1, 0.0]),
            ([1.05, -0.56], [0.84, 0.21, -0.7, 0.35]),
            ([-0.02, 0.03], [0.01, 0.0, -0.03, 0.02]),
        ]
    ):
        d = c.step(_obs(k, x, z))
        cert = d.certificate
        assert cert.status == "optimal" and not cert.fallback
        want = saturate(cert.F @ np.asarray(x) + cert.K @ np.asarray(z), UMAX)
        np.testing.assert_allclose(d.u, want, rtol=1e-12, atol=1e-15)
        assert abs(d.u[0]) > 1e-3  # a real input, not a trivial zero
        np.testing.assert_allclose(cert.P, cert.gamma * np.linalg.inv(cert.Q), rtol=1e-12)


@pytest.mark.timeout(60)
def test_horizon_qp_input_bounded() -> None:
    """With the QP (H = 20): the QP's own u (whole plan) respects |u| <= u_max to solver tolerance
    (Clarabel ~1e-8 in normalised units, times s = ||x||), and the applied input is its first entry.
    (The bound binding is exercised on D-MPC's QP below: where the LMI is feasible the QP stays inside.)"""
    c = _ctrl(horizon=20)
    raw = []
    orig = c.qp.solve

    def spy(*a, **k):
        sol = orig(*a, **k)
        raw.append(sol)
        return sol

    c.qp.solve = spy
    for k, (x, z) in enumerate([([0.1, 0.0], [0.1, 0.0, 0.1, 0.0]), ([1.05, -0.56], [0.84, 0.21, -0.7, 0.35])]):
        d = c.step(_obs(k, x, z))
        assert d.qp_status == "optimal"
        assert raw[-1].ok
        s = np.linalg.norm(x)
        assert np.abs(raw[-1].u).max() <= UMAX[0] + 1e-7 * s
        assert abs(d.u[0]) <= UMAX[0]
        np.testing.assert_allclose(d.u, raw[-1].u[0], rtol=0, atol=1e-7 * s)
        assert d.plan.shape == (20, 2)


def _fail_every_form(monkeypatch, c) -> None:
    """Eq. 20 infeasible in every form the controller tries: with the feed-forward, and the K = 0 re-solve it
    falls back on when no kappa certifies (``lmi_no_ff``)."""
    for lmi in (c.lmi, c.lmi_no_ff):
        if lmi is not None:
            monkeypatch.setattr(lmi, "solve", lambda x_hat, ab, beta, E=None, theta=None, lmi=lmi: _failed(lmi, beta))


def _failed(lmi: AgentLMI, beta: float) -> LMICertificate:
    nan = np.full((2, 2), np.nan)
    return LMICertificate(
        gamma=np.nan,
        Q=nan,
        F=np.full((1, 2), np.nan),
        K=np.full((1, 4), np.nan),
        alpha=np.nan,
        beta=beta,
        status="none",
        fallback=False,
        solver_status="infeasible",
        lmi_min_eig=(),
        lmi_names=lmi.names,
        solve_time=0.0,
        Y=np.full((1, 2), np.nan),
    )


@pytest.mark.timeout(60)
def test_forced_failure_falls_back(monkeypatch) -> None:
    c = _ctrl(horizon=0, S=0.0)
    x, z = np.array([0.1, 0.0]), np.array([0.1, 0.0, 0.1, 0.0])
    good = c.step(_obs(0, x, z)).certificate
    assert good.status == "optimal"
    _fail_every_form(monkeypatch, c)
    x2, z2 = np.array([0.05, -0.02]), np.array([0.04, 0.01, 0.03, 0.0])
    d = c.step(_obs(1, x2, z2))
    cert = d.certificate
    assert cert.status == "fallback" and cert.fallback
    assert "infeasible" in cert.detail and cert.solver_status == "infeasible"
    np.testing.assert_array_equal(cert.F, good.F)
    np.testing.assert_array_equal(cert.K, good.K)
    np.testing.assert_array_equal(cert.Q, good.Q)
    assert cert.gamma == good.gamma
    np.testing.assert_allclose(d.u, saturate(good.F @ x2 + good.K @ z2, UMAX), rtol=1e-12)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("horizon", [0, 20])
def test_no_certificate_gives_zero_input(monkeypatch, horizon) -> None:
    c = _ctrl(horizon=horizon)
    _fail_every_form(monkeypatch, c)
    d = c.step(_obs(0, [0.1, 0.0], [0.1, 0.0, 0.1, 0.0]))
    assert d.certificate.status == "none" and d.certificate.fallback
    np.testing.assert_array_equal(d.u, [0.0])
    assert np.all(np.isnan(d.certificate.F))


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("method", ["rd-lmpc", "c-mpc"])
def test_vertex_switching_respects_bound(monkeypatch, method) -> None:
    """alpha switching between vertices every sample, 5 s, N = 3.

    The plant clips, so |u| <= 4 on the trajectory cannot fail by itself; the check that can is on the
    controllers' input *before* saturation (the LMI law's and the QP's |u| <= 4 are guarantees, not
    clips): recorded by wrapping ``saturate`` in the controller modules. Tolerance 1e-6 (solver).
    """
    seen = []

    def spy(u, u_max):
        seen.append(np.array(u, dtype=float))
        return saturate(u, u_max)

    monkeypatch.setattr(rd_mod if method == "rd-lmpc" else cmpc_mod, "saturate", spy)
    sc = Scenario(uncertainty=UncertaintySpec(kind="switching", hold=1), duration=5.0, seed=3)
    tr = simulate(sc, method)
    alpha = tr.weights[:, 1::2] - tr.weights[:, 0::2]  # two vertices per link: ((1-alpha)/2, (1+alpha)/2)
    assert set(np.unique(alpha)) == {-1.0, 1.0}
    assert np.abs(tr.u).max() <= 4.0
    assert len(seen) >= 50
    assert max(np.abs(u).max() for u in seen) <= 4.0 + 1e-6
    assert np.all(np.isfinite(tr.x)) and np.linalg.norm(tr.x[-1]) < np.linalg.norm(tr.x[0])
    statuses = [c.status for row in tr.certificates for c in row]
    print(
        f"\n{method} under vertex switching: {statuses.count('optimal')}/{len(statuses)} certificates optimal, "
        f"max |u| before saturation {max(np.abs(u).max() for u in seen):.3f}"
    )
    # C-MPC's Clarabel solve comes back optimal_inaccurate at a few ticks (measured 3 of 50), which the
    # controller treats as a fallback (previous gains): allowed, but it must stay rare.
    assert "none" not in statuses
    assert statuses.count("optimal") >= 0.9 * len(statuses)


@pytest.mark.timeout(60)
def test_dmpc_qp_respects_bounds() -> None:
    """D-MPC: a large state drives the QP to its bound; every planned |u| <= u_max + 1e-7 s (Clarabel)."""
    c = DistributedMPC(CHAIN.nominal[1], UMAX)
    x, z = np.array([3.0, 3.0]), np.array([1.2, 0.3, -1.0, 0.5])
    sol = c.qp.solve(x, np.tile(z, (20, 1)), c.P)
    assert sol.ok
    assert np.abs(sol.u).max() <= UMAX[0] + 1e-7 * np.linalg.norm(x)
    assert np.abs(sol.u).max() >= UMAX[0] - 1e-6  # the bound is active
    d = c.step(_obs(0, x, z))
    assert d.qp_status == "optimal" and abs(d.u[0]) <= UMAX[0]
    np.testing.assert_allclose(d.u, sol.u[0], rtol=0, atol=1e-9)  # same problem, same data: deterministic


@pytest.fixture(scope="module")
def terminal():
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), UMAX)
    x, z = np.array([0.1, 0.0]), np.array([0.1, 0.0, 0.1, 0.0])
    sol = lmi.solve(x, 0.1, 2 * z @ z)
    assert sol.ok
    return x, np.tile(z, (20, 1)), sol.gamma * np.linalg.inv(sol.Q), sol.Q


@pytest.mark.timeout(60)
def test_horizon_qp_scaling_exact(terminal) -> None:
    """Solving at x and at 1e-4 x (z * 1e-4, Q * 1e-8, u_max * 1e-4, S * 1e-4: the documented scaling,
    objective / s^2) gives u * 1e-4. Normalised problems are identical, so 1e-6 relative (solver tolerance)."""
    x, z, P, Q = terminal
    S = 0.01 * np.eye(1)
    a = HorizonQP(CHAIN.nominal[1], np.eye(2), np.eye(1), S, UMAX, 20).solve(x, z, P, Q)
    b = HorizonQP(CHAIN.nominal[1], np.eye(2), np.eye(1), 1e-4 * S, 1e-4 * UMAX, 20).solve(
        1e-4 * x, 1e-4 * z, P, 1e-8 * Q
    )
    assert a.ok and b.ok
    np.testing.assert_allclose(b.u, 1e-4 * a.u, rtol=1e-6, atol=1e-6 * 1e-4 * np.abs(a.u).max())
    np.testing.assert_allclose(b.x, 1e-4 * a.x, rtol=1e-6, atol=1e-6 * 1e-4 * np.abs(a.x).max())


@pytest.mark.timeout(60)
def test_horizon_qp_homogeneous_without_lasso(terminal) -> None:
    """S = 0 and the input bound inactive: the QP is homogeneous, u(1e-4 x) = 1e-4 u(x) with the same
    u_max (1e-5 relative: Clarabel tolerance ~1e-8 on O(1) normalised values, amplified by conditioning)."""
    x, z, P, Q = terminal
    qp = HorizonQP(CHAIN.nominal[1], np.eye(2), np.eye(1), np.zeros((1, 1)), UMAX, 20)
    a = qp.solve(x, z, P, Q)
    assert a.ok and np.abs(a.u).max() < 0.5 * UMAX[0]
    b = qp.solve(1e-4 * x, 1e-4 * z, P, 1e-8 * Q)
    assert b.ok
    np.testing.assert_allclose(b.u / 1e-4, a.u, rtol=1e-5, atol=1e-5 * np.abs(a.u).max())
