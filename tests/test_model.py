"""Tests of the chain model, its discretisation and the uncertainty / noise signals (no network)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad_vec, solve_ivp
from scipy.linalg import expm

from rdlmpc.plant.discrete import agent_model, discretise, zoh
from rdlmpc.plant.hull import held_input_error, hull_error
from rdlmpc.plant.model import ChainSpec, true_step
from rdlmpc.plant.uncertainty import NoiseSpec, UncertaintySpec, noise_of, realise, weights_from_alpha
from rdlmpc.plant.validate import ConfigError

TS = 0.1


def _alpha(signal: UncertaintySpec, n_links: int, n_ticks: int, seed: int) -> np.ndarray:
    """The chain's alpha_i(t), (n_ticks, n_links), from a run's realisation (two vertices per link)."""
    w = realise(ChainSpec(n_links=n_links).system(), signal, NoiseSpec(), n_ticks, TS, seed).weights
    assert w.shape == (n_ticks, 2 * n_links)
    np.testing.assert_allclose(w.reshape(n_ticks, n_links, 2).sum(axis=2), 1.0, rtol=0, atol=1e-15)
    return w[:, 1::2] - w[:, 0::2]  # weights ((1 - alpha) / 2, (1 + alpha) / 2)


# -- zero-order hold ----------------------------------------------------------------
@pytest.mark.parametrize("alpha", [(-1.0, 1.0, 0.3), (0.0, 0.0, 0.0), (1.0, 1.0, -1.0)])
def test_zoh_matches_expm_and_quadrature(alpha) -> None:
    """Phi against expm(A Ts) directly; Gamma against adaptive quadrature of int_0^Ts e^{As} B ds.

    Tolerance 1e-12 absolute: entries are O(1); expm (Pade, scaling and squaring) and the Van Loan
    block exponential agree to a few ulps, quad_vec is run with epsabs 1e-14.
    """
    spec = ChainSpec()
    A, B = spec.continuous(np.array(alpha))
    Phi, Gam = zoh(A, B, TS)
    np.testing.assert_allclose(Phi, expm(A * TS), rtol=0, atol=1e-12)
    integral, _ = quad_vec(lambda s: expm(A * s) @ B, 0.0, TS, epsabs=1e-14, epsrel=1e-13)
    np.testing.assert_allclose(Gam, integral, rtol=0, atol=1e-12)


def test_zoh_rejects_bad_sample_time() -> None:
    A, B = ChainSpec().continuous()
    for Ts in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="Ts"):
            zoh(A, B, Ts)


@pytest.mark.parametrize("i", [0, 1, 2])
@pytest.mark.parametrize("a", [-1.0, 0.0, 0.7])
def test_agent_model_without_coupling_is_zoh_of_A_ii(i: int, a: float) -> None:
    """coupling = 0: D = 0 exactly and (A, B) = zoh(A_ii, B_i) (same routine, 1e-14: round-off only)."""
    spec = ChainSpec(coupling=0.0)
    m = agent_model(spec.system(), i, TS, weights_from_alpha(a))
    Phi, Gam = zoh(spec.A_ii(i, a), spec.B_i(i), TS)
    np.testing.assert_allclose(m.A, Phi, rtol=0, atol=1e-14)
    np.testing.assert_allclose(m.B, Gam, rtol=0, atol=1e-14)
    assert m.D.shape == (2, 2 * len(spec.neighbours(i)))
    assert np.all(m.D == 0.0)
    # ...and with the paper's coupling the D block is not zero (so the check above is not vacuous).
    assert np.abs(agent_model(ChainSpec().system(), i, TS, weights_from_alpha(a)).D).max() > 0.05


def test_true_step_matches_solve_ivp() -> None:
    """true_step against an RK45 (DOP853) integration of the continuous coupled chain, alpha and u held.

    solve_ivp with rtol 1e-10, atol 1e-12 over one sample: the integrator's global error is
    ~1e-11 on O(0.1) states, so 1e-9 absolute leaves room for it.
    """
    spec = ChainSpec()
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.uniform(-1, 1, 6)
        u = rng.uniform(-4, 4, 3)
        alpha = rng.uniform(-1, 1, 3)
        A, B = spec.continuous(alpha)
        sol = solve_ivp(lambda t, s: A @ s + B @ u, (0.0, TS), x, method="DOP853", rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(true_step(spec, x, u, alpha, TS), sol.y[:, -1], rtol=0, atol=1e-9)


def test_chain_is_open_loop_unstable() -> None:
    """Stiffness matrix eigenvalue -0.4 + sqrt 2 > 0, so A has a real eigenvalue +sqrt(-0.4 + sqrt 2).

    A = [[0, I], [K, 0]] in (angles, rates) order, so its eigenvalues are +-sqrt(eig K);
    tolerance 1e-12 (float64 eigensolver on O(1) entries).
    """
    stiff = np.array([[-0.4, 1, 0], [1, -0.4, 1], [0, 1, -0.4]])
    lam = np.linalg.eigvalsh(stiff).max()
    assert abs(lam - (-0.4 + np.sqrt(2))) < 1e-12
    A, _ = ChainSpec().continuous()
    ev = np.linalg.eigvals(A)
    assert ev.real.max() > 0.5
    assert abs(ev.real.max() - np.sqrt(lam)) < 1e-12
    # Each link alone (coupling 0) is a marginally stable oscillator: the instability is the coupling's.
    A0, _ = ChainSpec(coupling=0.0).continuous()
    assert np.abs(np.linalg.eigvals(A0).real).max() < 1e-12


@pytest.mark.parametrize("n", [2, 3, 4])
def test_chain_vertices_count(n: int) -> None:
    dc = discretise(ChainSpec(n_links=n), TS)
    verts = dc.whole_vertices()
    assert len(verts) == 2**n
    assert all(P.shape == (2 * n, 2 * n) and G.shape == (2 * n, n) for P, G in verts)
    # all distinct (one per sign pattern); Frobenius distance well above round-off
    flat = [P.ravel() for P, _ in verts]
    assert min(np.linalg.norm(a - b) for k, a in enumerate(flat) for b in flat[k + 1 :]) > 1e-3


def test_hull_error_small_and_growing(capsys) -> None:
    """The hull of the two discretised vertices approximates exp(A(alpha) Ts) to ~1e-7 at Ts = 0.1.

    The figure is printed (measured 1.21e-7 absolute, 8.5e-8 relative); bound 1e-6. It must grow with Ts
    (second-order in alpha, ~Ts^4 here: only the [0, 1] entry of A depends on alpha).
    """
    spec = ChainSpec()
    errs = {Ts: hull_error(spec, Ts) for Ts in (0.05, 0.1, 0.2, 0.5)}
    with capsys.disabled():
        for Ts, e in errs.items():
            print(
                f"\nhull_error Ts={Ts}: max_abs={e['max_abs']:.3e} max_rel={e['max_rel']:.3e} at agent "
                f"{e['worst_agent']}"
            )
    assert errs[0.1]["max_abs"] < 1e-6
    assert all(e["worst_agent"] in (0, 1, 2) for e in errs.values())  # an agent index (-1: no error at all)
    assert errs[0.1]["max_rel"] < 1e-6
    vals = [errs[t]["max_abs"] for t in sorted(errs)]
    assert all(b > 2 * a for a, b in zip(vals, vals[1:]))


def test_held_input_error_is_about_5e_3(capsys) -> None:
    """Math notes: ~5e-3 at Ts = 0.1. The leading term is c Ts^2 / 2 = 5e-3 (the neighbour's rate
    acting on its angle inside the sample); the next order is O(Ts^3 / 6 * 0.4) ~ 7e-5, so 1 %."""
    spec = ChainSpec()
    e = held_input_error(spec, 0.1)
    with capsys.disabled():
        print(f"\nheld_input_error Ts=0.1: {e:.4e}")
    assert abs(e - 5e-3) <= 0.01 * 5e-3
    assert held_input_error(spec, 0.2) > 3.5 * e  # ~Ts^2 growth


# -- configuration errors -----------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(n_links=1), "chain.n_links"),
        (dict(n_links=2.0), "chain.n_links"),
        (dict(J_L=[1.0, 1.0]), "chain.J_L"),
        (dict(K_s=[0.4, 0.4, 0.4, 0.4]), "chain.K_s"),
        (dict(J_L=-1.0), "chain.J_L"),
        (dict(J_L=0.0), "chain.J_L"),
        (dict(K_s=-0.1), "chain.K_s"),
        (dict(B_L=-0.1), "chain.B_L"),
        (dict(u_max=0.0), "chain.u_max"),
        (dict(u_max=[4.0, -4.0, 4.0]), "chain.u_max"),
        (dict(x0=(0.1, 0.0, 0.0)), "chain.x0"),
        (dict(x0=(0.1,)), "chain.x0"),
        (dict(x0=(0.1, float("nan"))), "chain.x0"),
        (dict(J_L=float("nan")), "chain.J_L"),
        (dict(coupling=[1.0, float("nan"), 1.0]), "chain.coupling"),
        (dict(uncertainty=float("inf")), "chain.uncertainty"),
    ],
)
def test_chainspec_bad_config(kwargs, field) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        ChainSpec(**kwargs)


def test_chainspec_per_link_lists_and_broadcast() -> None:
    s = ChainSpec(n_links=2, J_L=[1.0, 2.0], x0=(0.1, 0.0, 0.2, 0.0))
    assert s.J_L == (1.0, 2.0) and s.K_s == (0.4, 0.4)
    np.testing.assert_array_equal(s.x0_vector(), [0.1, 0.0, 0.2, 0.0])
    np.testing.assert_array_equal(ChainSpec().x0_vector(), [0.1, 0.0] * 3)


# -- alpha signals ----------------------------------------------------------------
@pytest.mark.parametrize("kind", ["constant", "random", "sinusoid", "switching"])
def test_alpha_signal_in_range_and_seeded(kind: str) -> None:
    sig = UncertaintySpec(kind=kind, value=0.5, hold=7)
    a1 = _alpha(sig, 3, 500, seed=1)
    a2 = _alpha(sig, 3, 500, seed=1)
    a3 = _alpha(sig, 3, 500, seed=2)
    assert a1.shape == (500, 3)
    assert np.all(a1 >= -1.0) and np.all(a1 <= 1.0)
    np.testing.assert_array_equal(a1, a2)  # same seed: bit-identical
    if kind == "constant":
        assert np.all(a1 == 0.5)
    else:
        assert not np.array_equal(a1, a3)  # different seeds differ
        assert a1.std() > 0.3  # it actually varies over [-1, 1]


@pytest.mark.parametrize("hold", [1, 3, 20])
def test_switching_takes_vertices_and_holds(hold: int) -> None:
    a = _alpha(UncertaintySpec(kind="switching", hold=hold), 3, 401, seed=5)
    assert set(np.unique(a)) == {-1.0, 1.0}
    for b in range(0, 401, hold):
        blk = a[b : b + hold]
        assert np.all(blk == blk[0])  # constant within a hold block
    # redraws do switch sometimes (fair coin over ~400/hold draws per link)
    starts = a[::hold]
    assert np.any(starts[1:] != starts[:-1])


def test_random_holds() -> None:
    a = _alpha(UncertaintySpec(kind="random", hold=10), 2, 100, seed=0)
    assert np.all(a.reshape(10, 10, 2) == a[::10][:, None, :])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(kind="bogus"), "uncertainty.kind"),
        (dict(value=1.5), "uncertainty.value"),
        (dict(hold=0), "uncertainty.hold"),
        (dict(period=0.0), "uncertainty.period"),
        (dict(amplitude=2.0), "uncertainty.amplitude"),
    ],
)
def test_alpha_signal_bad_config(kwargs, field) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        UncertaintySpec(**kwargs)


# -- noise ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, field, what",
    [
        (dict(process=-1e-6), "noise.process", "a variance must be >= 0"),
        (dict(process=[1e-6, -1e-6]), "noise.process", "variances must be >= 0"),
        (dict(process=[[1e-6, 1e-7], [0.0, 1e-6]]), "noise.process", "symmetric"),
        (dict(process=[[1.0, 2.0], [2.0, 1.0]]), "noise.process", "semidefinite"),
        (dict(process=[1e-6, 1e-6, 1e-6]), "noise.process", r"\(agent 'link0', n_x = 2\).*shape \(3,\)"),
        (dict(process=np.eye(3).tolist()), "noise.process", r"\(agent 'link0', n_x = 2\).*shape \(3, 3\)"),
        (dict(measurement=-1.0), "noise.measurement", "a variance must be >= 0"),
        (dict(measurement=[1.0, 1.0]), "noise.measurement", r"\(agent 'link0', n_y = 1\).*shape \(2,\)"),
        (dict(measurement=float("nan")), "noise.measurement", "got nan"),
    ],
)
def test_noise_spec_bad_config(kwargs, field, what) -> None:
    # NoiseSpec checks what it can alone; a size is checked where it meets an agent (noise_of).
    with pytest.raises(ConfigError, match=rf"^{field.replace('.', chr(92) + '.')}.*{what}"):
        noise = NoiseSpec(**kwargs)
        for agent in ChainSpec().system().agents:
            noise_of(agent, noise)


def test_realise_noise_statistics() -> None:
    """Sample covariance of w against Q_w, and of v against R_v.

    With n independent Gaussian samples, the sample covariance entry (a, b) has standard error
    sqrt((Q_aa Q_bb + Q_ab^2) / n); we allow 5 sigma (a false alarm every ~2e6 runs; the seed is fixed anyway).
    """
    Qw = np.array([[2e-4, 5e-5], [5e-5, 1e-4]])
    Rv = 3e-4
    T, N = 20000, 3
    system = ChainSpec(n_links=N).system()
    d = realise(system, UncertaintySpec(), NoiseSpec(process=Qw.tolist(), measurement=Rv), T, TS, seed=11)
    assert d.w.shape == (T, 2 * N) and d.v.shape == (T + 1, N) and d.weights.shape == (T, 2 * N)
    w = d.w.reshape(T * N, 2)
    n = w.shape[0]
    S = w.T @ w / n  # zero mean is known
    se = np.sqrt((np.outer(np.diag(Qw), np.diag(Qw)) + Qw**2) / n)
    assert np.all(np.abs(S - Qw) <= 5 * se), (S, Qw, se)
    v = d.v.ravel()
    assert abs(v @ v / v.size - Rv) <= 5 * np.sqrt(2 * Rv**2 / v.size)
    # links are independent: cross-link covariance ~ 0 within 5 standard errors sqrt(Q_aa Q_bb / T)
    c01 = d.w[:, 0] @ d.w[:, 2] / T
    assert abs(c01) <= 5 * np.sqrt(Qw[0, 0] ** 2 / T)
    # seeded: same seed identical, different seed different
    d2 = realise(system, UncertaintySpec(), NoiseSpec(process=Qw.tolist(), measurement=Rv), T, TS, seed=11)
    d3 = realise(system, UncertaintySpec(), NoiseSpec(process=Qw.tolist(), measurement=Rv), T, TS, seed=12)
    np.testing.assert_array_equal(d.w, d2.w)
    assert not np.array_equal(d.w, d3.w)


def test_realise_semidefinite_process_noise() -> None:
    """Noise on the rate only (rank-1 Q_w) is allowed and puts exactly zero on the angle."""
    d = realise(
        ChainSpec(n_links=2).system(),
        UncertaintySpec(),
        NoiseSpec(process=[0.0, 1e-4], measurement=1e-6),
        1000,
        TS,
        seed=0,
    )
    w = d.w.reshape(-1, 2)
    assert np.abs(w[:, 0]).max() == 0.0  # exact: eigh of a diagonal matrix gives unit eigenvectors
    assert w[:, 1].std() > 5e-3
