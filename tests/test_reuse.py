"""LMI reuse (``rd_lmpc.lmi_reuse``): keep the last solution while it certifies at the new data.

What must hold: a reused solution satisfies every block of eq. 20 at *this* step's data,
checked here independently of :meth:`AgentLMI.recheck` by rebuilding the blocks in original
coordinates; a solution that no longer certifies is not reused; the closed loop with reuse
matches the every-step loop's cost. With headroom (``rd_lmpc.lmi_headroom``) a fresh solution
is certified at its own step's data and keeps certifying where the tight one already fails.
"""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.agents.base import STATUS_OPTIMAL, STATUS_REUSED
from rdlmpc.agents.lmi import certified, lmi_blocks
from rdlmpc.agents.rdlmpc import RDLMPCController
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import preset

CHAIN = discretise(ChainSpec(), 0.1)
UMAX = np.array([4.0])
I = 1  # the middle link: two neighbours, the largest LMI


def _ctrl(**kw) -> RDLMPCController:
    return RDLMPCController(CHAIN.nominal[I], CHAIN.vertices[I], UMAX, RDLMPCParams(**kw))


def _min_eigs_original(ctrl: RDLMPCController, sol, x: np.ndarray) -> tuple[float, ...]:
    """Smallest eigenvalue of each block of eq. 20 in original coordinates (no normalisation)."""
    lmi = ctrl.lmi
    blocks = lmi_blocks(
        lmi.vertices,
        lmi.M_half,
        lmi.R_half,
        sol.Q,
        sol.Y,
        sol.K,
        sol.gamma,
        x,
        sol.alpha,
        sol.alpha * sol.beta,
        sol.beta,
        lmi.u_max**2,
        None,
        sol.containment_multiplier,
    )
    return tuple(float(np.linalg.eigvalsh(b).min()) for b in blocks), blocks


@pytest.mark.timeout(60)
def test_recheck_at_own_data_equals_solve() -> None:
    """At the data it was solved for, the re-check computes the same blocks as the solve's own
    check (same arithmetic after the same rescaling): eigenvalues equal to 1e-12 relative."""
    c = _ctrl()
    x, ab, beta = np.array([0.08, -0.03]), 0.15, 0.02
    sol = c.lmi.solve(x, ab, beta)
    assert sol.ok
    r = c.lmi.recheck(sol, x, ab, beta)
    assert r.ok and r.solver_status == "reused" and r.solve_time == 0.0
    np.testing.assert_allclose(r.lmi_min_eig, sol.lmi_min_eig, rtol=1e-9, atol=1e-12)
    assert r.gamma == sol.gamma and np.array_equal(r.Q, sol.Q) and np.array_equal(r.K, sol.K)


@pytest.mark.timeout(120)
def test_recheck_equals_the_blocks_built_at_the_normalised_data() -> None:
    """The re-check scales blocks built once per solution (its docstring); it must give the
    eigenvalues of :func:`lmi_blocks` evaluated afresh at the normalised data of each step, to
    rounding (1e-13 of the block's size: a few ulps of order-one entries, measured 8e-16), and the
    same verdict. Solutions alternate, so a template kept for the wrong solution would show."""
    c = _ctrl()
    lmi = c.lmi
    rng = np.random.default_rng(5)
    sols = []
    while len(sols) < 6:
        x = rng.standard_normal(2) * 10 ** rng.uniform(-4, 0)
        sol = lmi.solve(x, 0.15, float(x @ x) * rng.uniform(0.05, 2.0))
        if sol.ok:
            sols.append((x, sol))
    verdicts = set()
    for t in range(120):
        x, sol = sols[t % len(sols)]
        x2 = x * rng.uniform(0.5, 1.3) + rng.standard_normal(2) * 0.1 * np.linalg.norm(x)
        b2 = sol.beta * rng.uniform(0.5, 1.5)
        ab = sol.alpha * sol.beta
        # an estimation-error shape every other step (the containment block's E entries)
        E = None if t % 2 else rng.standard_normal((2, 2)) * 0.05 * np.linalg.norm(x)
        r = lmi.recheck(sol, x2, ab, b2, E)
        s = np.linalg.norm(x2)
        bn = b2 / s**2
        blocks = lmi_blocks(
            lmi.vertices,
            lmi.M_half,
            lmi.R_half,
            sol.Q / s**2,
            sol.Y / s**2,
            sol.K,
            sol.gamma / s**2,
            x2 / s,
            ab / bn,
            ab,
            bn,
            (lmi.u_max / s) ** 2,
            None if E is None else E / s,
            sol.containment_multiplier,
        )
        eig = [float(np.linalg.eigvalsh(b).min()) for b in blocks]
        for b, e, got in zip(blocks, eig, r.lmi_min_eig):
            assert abs(got - e) <= 1e-13 * max(1.0, float(np.abs(b).max())), (t, got, e)
        assert r.ok == certified(blocks, tuple(eig), lmi.cert_tol)
        verdicts.add(r.ok)
    assert verdicts == {True, False}  # both outcomes exercised


@pytest.mark.timeout(60)
def test_recheck_rejects_what_no_longer_holds() -> None:
    """Outside the ellipsoid, or with a larger interaction bound beta, the old solution fails:
    the named block's smallest eigenvalue is negative by far more than the tolerance."""
    c = _ctrl()
    x, ab, beta = np.array([0.08, -0.03]), 0.15, 0.02
    sol = c.lmi.solve(x, ab, beta)
    assert sol.ok
    xin = c.lmi.recheck(sol, 0.5 * x, ab, beta)  # well inside: x' Q^-1 x shrinks by 4
    assert xin.ok
    out = c.lmi.recheck(sol, 3.0 * x, ab, beta)  # x' Q^-1 x grows by 9: outside {x' Q^-1 x <= 1}
    assert not out.ok
    assert out.lmi_min_eig[c.lmi.names.index("x_in_ellipsoid")] < -1e-3
    big = c.lmi.recheck(sol, x, ab, 1e3 * beta)  # ||z||^2 <= beta far larger: the input LMI must fail
    assert not big.ok
    assert min(big.lmi_min_eig[1:]) < -1e-3


@pytest.mark.timeout(60)
def test_headroom_solution_holds_where_the_tight_one_fails() -> None:
    """Solved at (1.1 x, 1.21 beta): certified at the actual data (blocks rebuilt in original
    coordinates, 1e-7 relative), and still certified after x grows by 5 % or beta by 10 %, where
    the tight minimum-gamma solution (x on its ellipsoid's boundary) already fails."""
    c = _ctrl(lmi_reuse=True, lmi_headroom=1.1)
    x, ab, beta = np.array([0.08, -0.03]), 0.15, 0.02
    tight, wide = c.lmi.solve(x, ab, beta), c.lmi.solve_with_headroom(x, ab, beta, 1.1)
    assert tight.ok and wide.ok and wide.beta == beta
    eig, blocks = _min_eigs_original(c, wide, x)
    scale = [max(float(np.abs(b).max()), 1e-300) for b in blocks]
    assert all(e >= -1e-7 * sc for e, sc in zip(eig, scale)), eig
    for x2, beta2 in ((1.05 * x, beta), (x, 1.1 * beta)):
        assert c.lmi.recheck(wide, x2, ab, beta2).ok
    assert not all(c.lmi.recheck(tight, x2, ab, beta2).ok for x2, beta2 in ((1.05 * x, beta), (x, 1.1 * beta)))
    assert c.lmi.solve_with_headroom(x, ab, beta, 1.0).gamma == tight.gamma  # rho = 1: the tight solve


@pytest.mark.timeout(180)
@pytest.mark.parametrize("headroom", [1.0, 1.1])
def test_closed_loop_reused_certificates_hold_at_their_step(headroom: float) -> None:
    """Paper preset, seed 0, 20 s, lmi_reuse on (with and without headroom): most steps reuse, and
    every reused (and every fresh) certificate's blocks, rebuilt in original coordinates at that
    step's x(k|k), alpha, beta, are PSD to the certification tolerance (1e-7 relative,
    :func:`certified`)."""
    cfg = preset("paper").replace(rd_lmpc={"lmi_reuse": True, "lmi_headroom": headroom}, run={"duration": 20.0})
    seen = []
    import rdlmpc.agents.rdlmpc as rd

    orig = rd.RDLMPCController.step

    def spy(self, obs):
        d = orig(self, obs)
        seen.append((self, np.array(obs.x_hat), d.certificate, self.last))
        return d

    rd.RDLMPCController.step = spy
    try:
        traj = simulate(cfg.scenario, "rd-lmpc", cfg.method_params)
    finally:
        rd.RDLMPCController.step = orig
    statuses = [cert.status for _, _, cert, _ in seen]
    n_reused = statuses.count(STATUS_REUSED)
    assert set(statuses) <= {STATUS_OPTIMAL, STATUS_REUSED}
    assert n_reused >= 0.9 * len(statuses), f"only {n_reused} of {len(statuses)} steps reused"
    for ctrl, x, cert, last in seen:
        if ctrl.params.lmi_reuse and cert.status in (STATUS_OPTIMAL, STATUS_REUSED):
            eig, blocks = _min_eigs_original(ctrl, last, x)
            # original coordinates: blocks of size ~||x||^2, so the tolerance is relative to each block
            scale = [max(float(np.abs(b).max()), 1e-300) for b in blocks]
            assert all(e >= -1e-7 * s for e, s in zip(eig, scale)), (cert.status, eig)
            assert certified([b / s for b, s in zip(blocks, scale)], tuple(e / s for e, s in zip(eig, scale)), 1e-7)
    assert np.all(np.abs(traj.u) <= 4.0)


@pytest.mark.timeout(240)
def test_reuse_keeps_the_closed_loop_cost() -> None:
    """Reuse (with and without headroom) against solving every step on the paper preset, seed 0
    x 20 s: reuse costs at most 1 % more (the paper's RD-LMPC vs C-MPC claim). Measured before the
    certified applied input: -0.07 % and -0.10 % over 3 seeds; with it (issue 14), -1.5 % to -2.5 %:
    a reused certificate is not the tightest, and the QP's constraint (*) at u_0 is then less tight.
    Fewer than 5 % of the steps solve eq. 20 (measured 1.1 %), and fewer still with headroom."""
    ratios, solved, steps = [], {1.0: 0, 1.1: 0}, 0
    for seed in (0,):
        base = preset("paper").replace(run={"seed": seed})
        every = simulate(base.scenario, "rd-lmpc", base.method_params).cost()
        for headroom in solved:
            r = base.replace(rd_lmpc={"lmi_reuse": True, "lmi_headroom": headroom})
            tr = simulate(r.scenario, "rd-lmpc", r.method_params)
            ratios.append(tr.cost() / every)
            for row in tr.certificates:
                steps += len(row) * (headroom == 1.0)
                solved[headroom] += sum(c.status == STATUS_OPTIMAL for c in row)
    assert all(q <= 1.01 for q in ratios), ratios
    assert solved[1.0] < 0.05 * steps, (solved, steps)
    # headroom: the warm-up's solution lasts (measured: no solve in the run, against 1.1 %)
    assert solved[1.1] < solved[1.0], solved


def test_reuse_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"rd_lmpc\.lmi_max_age"):
        RDLMPCParams(lmi_max_age=-1)
    with pytest.raises(ConfigError, match=r"rd_lmpc\.lmi_reuse"):
        RDLMPCParams(lmi_reuse="yes")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"rd_lmpc\.lmi_headroom: 1.1 needs lmi_reuse"):
        RDLMPCParams(lmi_headroom=1.1)
    for bad in (0.9, float("nan"), "1.1", True, 11.0):
        with pytest.raises(ConfigError, match=r"rd_lmpc\.lmi_headroom: expected a number in \[1, 10\]"):
            RDLMPCParams(lmi_reuse=True, lmi_headroom=bad)  # type: ignore[arg-type]


@pytest.mark.timeout(60)
def test_warm_up_solution_kept_only_with_reuse() -> None:
    """With lmi_reuse the warm-up's certified solution serves tick 0 (no burst of SDP solves when
    every agent starts at once); without it the warm-up leaves no trace."""
    from rdlmpc.agents.base import LocalObservation

    obs = LocalObservation(k=0, x_hat=np.array([0.1, 0.0]), z_hat=np.array([0.1, 0.0, 0.1, 0.0]))
    for reuse, want in ((True, STATUS_REUSED), (False, STATUS_OPTIMAL)):
        c = _ctrl(lmi_reuse=reuse)
        c.warm_up(obs)
        assert (c.last is not None) == reuse
        assert c.step(obs).certificate.status == want
