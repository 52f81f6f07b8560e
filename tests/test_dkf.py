"""Tests of the distributed Kalman filter (eq. 28-34) and the standard predictor it reduces to."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from rdlmpc.agents.dkf import DistributedKalmanFilter, KalmanPredictor, NeighbourEstimate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.plant import SystemPlant
from rdlmpc.plant.uncertainty import NoiseSpec, UncertaintySpec, noise_of
from rdlmpc.plant.validate import ConfigError

TS = 0.1
QW = np.array([[1e-4, 2e-5], [2e-5, 3e-4]])
RV = np.array([[2e-4]])


def _dkf(dc, i, form="consistent", Qw=QW, Rv=RV, x0=None, S0=None):
    m = dc.nominal[i]
    x0 = np.zeros(2) if x0 is None else x0
    S0 = 1e-2 * np.eye(2) if S0 is None else S0
    return DistributedKalmanFilter(m, Qw, Rv, tuple(Rv for _ in m.neighbours), x0, S0, form=form)


def _random_nb(rng, k):
    return tuple(
        NeighbourEstimate(rng.normal(size=2), rng.normal(size=1), np.diag(rng.uniform(0.1, 1, 2))) for _ in range(k)
    )


@pytest.mark.parametrize("form", ["consistent", "paper"])
@pytest.mark.parametrize("i", [0, 1, 2])
def test_uncoupled_dkf_equals_kalman_predictor(form: str, i: int) -> None:
    """coupling = 0: every A_ij = 0, so L_ij = 0 and the DKF is the standard predictor, step for step.

    The neighbour data are random (they must have no effect). Tolerance 1e-12 (absolute, O(1)
    quantities; the two recursions are the same float64 arithmetic plus exact zeros).
    """
    dc = discretise(ChainSpec(coupling=0.0), TS)
    m = dc.nominal[i]
    rng = np.random.default_rng(i)
    x0, S0 = rng.normal(size=2), np.diag([0.5, 2.0])
    f = _dkf(dc, i, form, x0=x0, S0=S0)
    kp = KalmanPredictor(m.A, m.B, m.C, QW, RV, x0, S0)
    for _ in range(50):
        y, u = rng.normal(size=1), rng.normal(size=1)
        np.testing.assert_allclose(f.filtered(y), kp.filtered(y), rtol=0, atol=1e-12)
        f.update(y, u, _random_nb(rng, len(m.neighbours)))
        kp.update(y, u)
        np.testing.assert_allclose(f.x_prior, kp.x_prior, rtol=0, atol=1e-12)
        np.testing.assert_allclose(f.sigma, kp.sigma, rtol=0, atol=1e-12)


@pytest.mark.parametrize("form", ["consistent", "paper"])
def test_uncoupled_covariance_converges_to_dare(form: str) -> None:
    """Sigma(k|k-1) -> the predictor DARE solution solve_discrete_are(A', C', Q_w, R_v).

    Relative tolerance 1e-9 after 400 steps: the error contracts geometrically (rate = spectral radius
    of A - L C, ~0.9 here), so 400 steps reach round-off; 1e-9 is the solver's (DARE) accuracy margin.
    """
    dc = discretise(ChainSpec(coupling=0.0), TS)
    m = dc.nominal[1]
    f = _dkf(dc, 1, form, S0=np.eye(2))
    for _ in range(400):
        f.update(np.zeros(1), np.zeros(1), _random_nb(np.random.default_rng(0), 2))
    P = solve_discrete_are(m.A.T, m.C.T, QW, RV)
    assert np.linalg.norm(f.sigma - P) <= 1e-9 * np.linalg.norm(P)
    L = f.own.gain()
    assert np.abs(np.linalg.eigvals(m.A - L @ m.C)).max() < 1.0


def test_neighbour_gain_cancels_coupling() -> None:
    """L_ij = A_ij C'(CC')^-1 gives A_ij - L_ij C = 0 for the chain (A_ij acts on the angle only).

    1e-15 absolute: A_ij's second column is exactly zero and the first is copied. A_ij itself is ~Ts
    (nonzero), so the cancellation is not trivial.
    """
    dc = discretise(ChainSpec(), TS)
    for i in range(3):
        f = _dkf(dc, i)
        C = dc.nominal[i].C
        assert len(f.L_ij) == len(dc.nominal[i].neighbours)
        for Aij, Lij in zip(f.A_ij, f.L_ij):
            assert np.abs(Aij).max() > 0.05
            np.testing.assert_allclose(Lij, Aij @ C.T @ np.linalg.inv(C @ C.T), rtol=0, atol=1e-15)
            np.testing.assert_allclose(Aij - Lij @ C, 0.0, rtol=0, atol=1e-15)


def test_neighbour_gain_uses_the_neighbours_own_output() -> None:
    """C_neighbours: L_ij = A_ij C_j'(C_j C_j')^-1 with the neighbour's C_j, not this agent's (eq. 34).

    A neighbour measuring angle and rate (C_j = I) has its whole A_ij cancelled; one measuring the
    rate alone leaves the angle column. Its neighbour_filtered update uses C_j too. 1e-15 absolute.
    """
    dc = discretise(ChainSpec(), TS)
    m = dc.nominal[1]
    Cs = (np.eye(2), np.array([[0.0, 1.0]]))
    Rs = (np.diag([2e-4, 3e-4]), np.array([[5e-4]]))
    f = DistributedKalmanFilter(m, QW, RV, Rs, np.zeros(2), np.eye(2), C_neighbours=Cs)
    for b, (Cj, Rj) in enumerate(zip(Cs, Rs)):
        Aij = m.D_block(b)
        np.testing.assert_allclose(f.L_ij[b], Aij @ Cj.T @ np.linalg.inv(Cj @ Cj.T), rtol=0, atol=1e-15)
        nb = NeighbourEstimate(np.array([0.3, -0.2]), np.ones(Cj.shape[0]), np.diag([0.5, 0.25]))
        S = nb.sigma
        want = nb.x_prior + S @ Cj.T @ np.linalg.solve(Cj @ S @ Cj.T + Rj, nb.innovation)
        np.testing.assert_allclose(f.neighbour_filtered(b, nb), want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.D_block(0) - f.L_ij[0] @ Cs[0], 0.0, rtol=0, atol=1e-15)
    assert np.abs(m.D_block(1) - f.L_ij[1] @ Cs[1]).max() > 0.05  # the angle column is not measured
    # default: this agent's own C for every neighbour (the chain)
    g = _dkf(dc, 1)
    assert all(np.array_equal(C, m.C) for C in g.C_neighbours)


def test_paper_and_consistent_forms_differ_by_neighbour_terms() -> None:
    """Same data, one update: priors identical, covariances differ by exactly
    sum_j [A_ij S_j A_ij' - (A_ij - L_ij C)S_j(...)' - L_ij R_vj L_ij'] (recomputed here from the notes).

    Tolerance 1e-16 absolute on O(1e-3) entries (a few ulps of float64).
    """
    dc = discretise(ChainSpec(), TS)
    rng = np.random.default_rng(7)
    fp, fc = _dkf(dc, 1, "paper"), _dkf(dc, 1, "consistent")
    nbs = _random_nb(rng, 2)
    y, u = rng.normal(size=1), rng.normal(size=1)
    fp.update(y, u, nbs)
    fc.update(y, u, nbs)
    np.testing.assert_array_equal(fp.x_prior, fc.x_prior)
    C = dc.nominal[1].C
    expected = np.zeros((2, 2))
    for b, nb in enumerate(nbs):
        Aij = dc.nominal[1].D[:, 2 * b : 2 * b + 2]
        Lij = Aij[:, :1]  # A_ij C'(CC')^-1 with C = [1 0]
        res = Aij - Lij @ C
        expected += Aij @ nb.sigma @ Aij.T - res @ nb.sigma @ res.T - Lij @ RV @ Lij.T
    assert np.abs(expected).max() > 1e-4  # the two forms really differ
    np.testing.assert_allclose(fp.sigma - fc.sigma, expected, rtol=0, atol=1e-15)


def test_prior_recursion_is_eq_28() -> None:
    """x_i(k+1|k) = A x + B u + sum_j A_ij x_j + L_ii e_i + sum_j L_ij e_j, recomputed (1e-15)."""
    dc = discretise(ChainSpec(), TS)
    m = dc.nominal[1]
    rng = np.random.default_rng(1)
    f = _dkf(dc, 1, x0=rng.normal(size=2), S0=np.diag([0.3, 0.7]))
    x, S = f.x_prior.copy(), f.sigma.copy()
    nbs = _random_nb(rng, 2)
    y, u = rng.normal(size=1), rng.normal(size=1)
    e = y - m.C @ x
    L = m.A @ S @ m.C.T @ np.linalg.inv(RV + m.C @ S @ m.C.T)
    want = m.A @ x + m.B @ u + L @ e
    for b, nb in enumerate(nbs):
        Aij = m.D[:, 2 * b : 2 * b + 2]
        want = want + Aij @ nb.x_prior + Aij[:, :1] @ nb.innovation
    f.update(y, u, nbs)
    np.testing.assert_allclose(f.x_prior, want, rtol=0, atol=1e-14)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("form", ["consistent", "paper"])
def test_dkf_tracks_noisy_chain(form: str) -> None:
    """Three DKFs on the true coupled chain (exact ZOH, alpha = 0, noise Q_w = R_v = 1e-4),
    stabilised by a centralized LQR on the true state (the filters are told u).

    * The normalised estimation error squared e' Sigma^-1 e (prior) averaged over 3 agents x 570 ticks
      should be 2 (chi-square, 2 dof) if Sigma is consistent; samples are time-correlated and the
      held-input model differs from the exact ZOH by ~5e-3 (tiny at |x| ~ 3e-2), so the bound is loose:
      [1.4, 2.8] (measured ~1.89).
    * The angle error RMS stays below 2 sqrt(R_v) (measured 1.34 sqrt(R_v)): small relative to the noise.
    """
    spec = ChainSpec()
    dc = discretise(spec, TS)
    noise = NoiseSpec(process=1e-4, measurement=1e-4)
    T = 600
    plant = SystemPlant(spec, TS, UncertaintySpec(kind="constant", value=0.0), noise, T, seed=4)
    Phi, Gam = dc.whole_nominal()
    P = solve_discrete_are(Phi, Gam, np.eye(6), np.eye(3))
    F = -np.linalg.solve(np.eye(3) + Gam.T @ P @ Gam, Gam.T @ P @ Phi)
    Q_w, R_v = noise_of(dc.system.agents[0], noise)  # the same for every link
    fs = [
        DistributedKalmanFilter(
            dc.nominal[i],
            Q_w,
            R_v,
            tuple(R_v for _ in dc.nominal[i].neighbours),
            spec.x0_vector()[2 * i : 2 * i + 2],
            1e-4 * np.eye(2),
            form=form,
        )
        for i in range(3)
    ]
    nees, err = [], []
    for k in range(T):
        y = plant.measure()
        x = plant.x.copy()
        if k >= 30:
            for i, f in enumerate(fs):
                e = x[2 * i : 2 * i + 2] - f.x_prior
                nees.append(e @ np.linalg.solve(f.sigma, e))
                err.append(e)
        u = F @ x
        nbs = [
            NeighbourEstimate(f.x_prior.copy(), f.innovation(y[i : i + 1]), f.sigma.copy()) for i, f in enumerate(fs)
        ]
        for i, f in enumerate(fs):
            f.update(y[i : i + 1], u[i : i + 1], tuple(nbs[j] for j in dc.nominal[i].neighbours))
        plant.apply(u)
    err = np.array(err)
    mean_nees = float(np.mean(nees))
    print(f"\nDKF ({form}) mean NEES {mean_nees:.3f}, error RMS {np.sqrt((err**2).mean(0))}")
    assert 1.4 <= mean_nees <= 2.8
    assert np.sqrt((err[:, 0] ** 2).mean()) <= 2.0 * np.sqrt(1e-4)


def test_bad_form_raises() -> None:
    dc = discretise(ChainSpec(), TS)
    with pytest.raises(ConfigError, match=r"estimator\.form"):
        _dkf(dc, 0, form="optimal")
    with pytest.raises(ConfigError, match="R_v_neighbours"):
        DistributedKalmanFilter(dc.nominal[1], QW, RV, (RV,), np.zeros(2), np.eye(2))
    with pytest.raises(ConfigError, match="C_neighbours: expected 2 entries, got 1"):
        DistributedKalmanFilter(dc.nominal[1], QW, RV, (RV, RV), np.zeros(2), np.eye(2), C_neighbours=(RV,))
    with pytest.raises(ConfigError, match=r"KalmanPredictor\.x0"):
        KalmanPredictor(dc.nominal[0].A, dc.nominal[0].B, dc.nominal[0].C, QW, RV, np.zeros(3), np.eye(2))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_noise_free_filter_stays_finite() -> None:
    noise = NoiseSpec(process=0.0, measurement=0.0)  # accepted by the config
    dc = discretise(ChainSpec(), TS)
    m = dc.nominal[0]
    Q_w, R_v = noise_of(dc.system.agents[0], noise)
    assert not Q_w.any() and not R_v.any()
    kp = KalmanPredictor(m.A, m.B, m.C, Q_w, R_v, np.array([0.1, 0.0]), 1e-4 * np.eye(2))
    for _ in range(100):
        kp.update(m.C @ kp.x_prior, np.zeros(1))
    assert np.all(np.isfinite(kp.sigma)) and np.all(np.isfinite(kp.x_prior))


def test_inv_psd_scalar_fast_path_is_the_eigh_formula() -> None:
    """The 1x1 shortcut gives the bits of the general formula (one output per link is the common
    case), across 255 decades and at the floor."""
    from rdlmpc.agents.dkf import inv_psd
    from rdlmpc.agents.dkf2x1 import S_FLOOR

    rng = np.random.default_rng(1)
    for s in [*10.0 ** rng.uniform(-250, 5, 500), 0.0, S_FLOOR, 2 * S_FLOOR]:
        S = np.array([[s]])
        lam, vec = np.linalg.eigh(S)
        keep = lam > S_FLOOR
        assert np.array_equal(inv_psd(S), (vec[:, keep] / lam[keep]) @ vec[:, keep].T), s


def test_a_restarted_filter_starts_from_the_measurement_alone() -> None:
    """``restart_from``: ``C x(k|k-1) = y`` and ``C Sigma C' = C C' R_v C C'`` on the measured directions, the
    given variance on the others (1e-12: a few roundings of order-one numbers)."""
    from rdlmpc.agents.dkf import KalmanPredictor

    C = np.array([[1.0, 0.0]])  # the chain's link: angle measured, rate not
    R_v = np.array([[0.04]])
    f = KalmanPredictor(np.eye(2), np.ones((2, 1)), C, np.eye(2), R_v, np.array([3.0, -2.0]), np.eye(2))
    f.restart_from(np.array([0.7]), 1e-2)
    np.testing.assert_allclose(C @ f.x_prior, [0.7], atol=1e-12)
    np.testing.assert_allclose(f.x_prior, [0.7, 0.0], atol=1e-12)
    np.testing.assert_allclose(f.sigma, np.diag([0.04, 1e-2]), atol=1e-12)
