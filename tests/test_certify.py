"""Inequality (*) at a given input for every ``||z||^2 <= beta`` (agents/certify.py), the QP's certified-input
constraint (agents/horizon_qp.py) and the estimation error inside the certificate (agents/rdlmpc.py).

Every check here evaluates (*) itself, ``g_l(z) = V(A x + B u + D z) - V(x) + x'Mx + u'Ru - alpha (gamma ||z||^2
- beta V(x))``, at sampled or gridded ``z``, not the module's formulas (docs/modelling.md, "Certified applied input").
"""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.agents.base import LocalObservation
from rdlmpc.agents.certify import InputCertifier, dual_bound, input_margin
from rdlmpc.agents.certinterval import cones_interval
from rdlmpc.agents.modelerror import chi2_quantile
from rdlmpc.agents.rdlmpc import RDLMPCController
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.validate import ConfigError

CHAIN = discretise(ChainSpec(), 0.1)


def _g(P, gamma, alpha, beta, M, R, A, B, D, x, u, Z):
    """(*)'s left minus right side at each row of ``Z`` (the definition, for the tests)."""
    xp = (A @ x + B @ u)[None, :] + Z @ D.T
    return (
        np.einsum("ki,ij,kj->k", xp, P, xp)
        - x @ P @ x
        + x @ M @ x
        + u @ R @ u
        - alpha * (gamma * np.sum(Z**2, axis=1) - beta * x @ P @ x)
    )


def _instance(rng, n, m, p, L):
    As = rng.normal(size=(L, n, n))
    Bs = rng.normal(size=(L, n, m))
    Ds = rng.normal(size=(L, n, p)) * rng.choice([0.05, 1.0, 3.0])
    G = rng.normal(size=(n, n))
    P = G @ G.T + 0.1 * np.eye(n)
    return P, rng.uniform(0.1, 5), rng.uniform(0, 3), rng.uniform(0.01, 3), (As, Bs, Ds)


#: Instances of the exactness check: alternating p = 1 and 2, and the hard case (b = 0) at trials 0 and 7,
#: one of each p; each instance costs a grid of 2 million points.
EXACT_TRIALS = 14


def test_bound_is_exact_for_one_and_two_neighbour_states() -> None:
    """The dual value equals the maximum over the ball found on a fine grid (p = 1: 400,001 points on
    [-sqrt(beta), sqrt(beta)]; p = 2: 1,000 radii x 1,000 angles and 10^6 angles on the boundary). g is
    a quadratic with Hessian norm h, so a grid of step d misses a stationary maximum by at most h d^2 / 2
    (d = 6e-6 sqrt(beta) on the boundary: < 1e-9 relative here), and an interior maximum is added exactly
    (the stationary point): tolerance 1e-8 relative to max(scale, |max g|). The hard case (b = 0:
    x = u = 0) is among the instances."""
    rng = np.random.default_rng(3)
    for trial in range(EXACT_TRIALS):
        p = 1 + trial % 2
        P, gamma, alpha, beta, (As, Bs, Ds) = _instance(rng, 2, 1, p, 2)
        M, R = np.eye(2), np.eye(1)
        x, u = (np.zeros(2), np.zeros(1)) if trial % 7 == 0 else (rng.normal(size=2), rng.normal(size=1))
        ex, scale = dual_bound(P, gamma, alpha, beta, M, R, (As, Bs, Ds), x, u)[:2]
        if p == 1:
            Z = np.linspace(-np.sqrt(beta), np.sqrt(beta), 400001)[:, None]
        else:
            r, t = np.meshgrid(np.sqrt(beta) * np.sqrt(np.linspace(0, 1, 1000)), np.linspace(0, 2 * np.pi, 1000))
            t1 = np.linspace(0, 2 * np.pi, 1_000_000)  # the boundary, where a nonconcave maximum lies, finer
            Z = np.vstack(
                [
                    np.column_stack([(r * np.cos(t)).ravel(), (r * np.sin(t)).ravel()]),
                    np.sqrt(beta) * np.column_stack([np.cos(t1), np.sin(t1)]),
                ]
            )
        for l in range(2):
            # an interior maximum is the stationary point of the quadratic: added exactly to the grid
            H = Ds[l].T @ P @ Ds[l] - alpha * gamma * np.eye(p)
            zs = -np.linalg.solve(H, Ds[l].T @ P @ (As[l] @ x + Bs[l] @ u))
            Zl = np.vstack([Z, zs[None, :]]) if zs @ zs <= beta else Z
            brute = _g(P, gamma, alpha, beta, M, R, As[l], Bs[l], Ds[l], x, u, Zl).max()
            assert ex[l] >= brute - 1e-12 * scale  # sound: an upper bound
            assert ex[l] - brute <= 1e-8 * max(float(scale), abs(brute), 1.0), (trial, l, ex[l], brute)


def test_bound_is_sound_in_any_dimensions_and_without_neighbours() -> None:
    """Random (n, m, p, L) up to (3, 2, 3, 3): the bound is >= (*) at 20,000 sampled z of the ball (boundary
    and interior) for every vertex, to 1e-12 of the scale (float64 round-off of sums of O(scale) terms).
    Without neighbours (p = 0) it is (*) itself."""
    rng = np.random.default_rng(11)
    for _ in range(150):
        n, m, p, L = (int(v) for v in (rng.integers(1, 4), rng.integers(1, 3), rng.integers(1, 4), rng.integers(1, 4)))
        P, gamma, alpha, beta, (As, Bs, Ds) = _instance(rng, n, m, p, L)
        M, R = np.eye(n), np.eye(m)
        x, u = rng.normal(size=n), rng.normal(size=m)
        ex, scale = dual_bound(P, gamma, alpha, beta, M, R, (As, Bs, Ds), x, u)[:2]
        Z = rng.normal(size=(10000, p))
        Z /= np.linalg.norm(Z, axis=1)[:, None]
        Z = np.vstack([Z, Z * rng.uniform(size=(10000, 1)) ** (1 / p)]) * np.sqrt(beta)
        for l in range(L):
            assert ex[l] >= _g(P, gamma, alpha, beta, M, R, As[l], Bs[l], Ds[l], x, u, Z).max() - 1e-12 * scale
        ex0 = dual_bound(P, gamma, alpha, beta, M, R, (As, Bs, np.zeros((L, n, 0))), x, u)[0]
        for l in range(L):
            assert ex0[l] == pytest.approx(
                _g(P, gamma, alpha, beta, M, R, As[l], Bs[l], np.zeros((n, 0)), x, u, np.zeros((1, 0)))[0],
                rel=1e-12,
                abs=1e-12 * float(scale),
            )


def test_certifier_keeps_its_cache_consistent() -> None:
    """The cached (P, alpha gamma) part gives the same bits as a fresh computation, whatever came before."""
    rng = np.random.default_rng(2)
    P1, g1, a1, b1, ABD = _instance(rng, 2, 1, 4, 2)
    P2 = P1 + 0.3 * np.eye(2)
    cert = InputCertifier(ABD, np.eye(2), np.eye(1))
    x, u = rng.normal(size=2), rng.normal(size=1)
    for P in (P1, P2, P1, P1, P2):
        got = cert.bound(P, g1, a1, b1, x, u)
        ref = dual_bound(P, g1, a1, b1, np.eye(2), np.eye(1), ABD, x, u)
        assert all(np.array_equal(a, b) for a, b in zip(got, ref))


def test_interval_is_the_cone_for_one_input() -> None:
    """``cones_interval``: its ends lie on the cones' boundaries (||c + T u|| = 1 at the binding vertex, 1e-9:
    the quadratic formula's round-off on O(1) data), points inside satisfy every cone, points just
    outside violate one; disjoint cones give an empty interval."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        cones = {}
        for l in range(2):
            cones[f"cert_T_{l}"] = rng.normal(size=(5, 1))
            cones[f"cert_c_{l}"] = rng.normal(size=5) * 0.4
        lo, hi = cones_interval(cones)
        norm = lambda u, l: float(np.linalg.norm(cones[f"cert_c_{l}"] + cones[f"cert_T_{l}"][:, 0] * u))  # noqa: E731
        if lo <= hi:
            assert max(norm(lo, l) for l in range(2)) == pytest.approx(1.0, abs=1e-9)
            assert max(norm(hi, l) for l in range(2)) == pytest.approx(1.0, abs=1e-9)
            for u in np.linspace(lo, hi, 7)[1:-1]:
                assert all(norm(u, l) <= 1.0 + 1e-12 for l in range(2))
            w = max(hi - lo, 1e-6) * 1e-3
            assert max(norm(lo - w, l) for l in range(2)) > 1.0 and max(norm(hi + w, l) for l in range(2)) > 1.0
        else:  # empty: no point of a fine grid is in both cones
            grid = np.linspace(-50, 50, 20001)
            inside = [
                np.linalg.norm(cones[f"cert_c_{l}"] + grid[:, None] * cones[f"cert_T_{l}"][:, 0], axis=1) <= 1.0
                for l in range(2)
            ]
            assert not np.any(inside[0] & inside[1])


def _controller(params: RDLMPCParams, i: int = 1) -> RDLMPCController:
    return RDLMPCController(CHAIN.nominal[i], CHAIN.vertices[i], np.array([4.0]), params)


@pytest.mark.parametrize("mode", ["constraint", "sdp"])
def test_applied_input_satisfies_star_on_the_whole_ball(mode: str) -> None:
    """One step of a middle link at a few states: the applied input (the QP's, both constraint forms) has
    margin >= 0 on the beta-ball (certify_ball = "beta"), and (*) at it holds at 20,000 sampled z of the ball for
    both vertices, to 1e-12 of the
    scale (round-off; the constraint leaves 1e-7 normalised room)."""
    rng = np.random.default_rng(0)
    c = _controller(RDLMPCParams(certify_input=mode, certify_ball="beta"))
    for x, z in (
        (np.array([0.1, 0.0]), np.array([0.1, 0.0, 0.1, 0.0])),
        (np.array([0.02, -0.05]), np.array([0.03, 0.01, -0.02, 0.0])),
    ):
        d = c.step(
            LocalObservation(k=0, x_hat=x, z_hat=z, x_cov=1e-6 * np.eye(2), z_cov=(1e-6 * np.eye(2), 1e-6 * np.eye(2)))
        )
        cert = d.certificate
        assert cert.applied == "qp" and cert.margin >= 0.0
        Z = rng.normal(size=(10000, 4))
        Z /= np.linalg.norm(Z, axis=1)[:, None]
        Z = np.vstack([Z, Z * rng.uniform(size=(10000, 1)) ** 0.25]) * np.sqrt(cert.beta)
        P = cert.P
        margin, scale = input_margin(P, cert.gamma, cert.alpha, cert.beta, np.eye(2), np.eye(1), c.lmi._ABD, x, d.u)
        assert margin == pytest.approx(cert.margin, rel=1e-9, abs=1e-15)
        for v in CHAIN.vertices[1]:
            assert (
                _g(P, cert.gamma, cert.alpha, cert.beta, np.eye(2), np.eye(1), v.A, v.B, v.D, x, d.u, Z).max()
                <= 1e-12 * scale
            )


def test_unchecked_qp_input_can_violate_star() -> None:
    """The check is not vacuous: at this state the plain QP's first input violates (*) for some z of the
    beta-ball (measured: margin -2.6e-2), and with the check the law is applied."""
    x, z = np.array([0.02, -0.05]), np.array([0.03, 0.01, -0.02, 0.0])
    obs = LocalObservation(k=0, x_hat=x, z_hat=z)
    off = _controller(RDLMPCParams(certify_input="off", certify_ball="beta")).step(obs).certificate
    assert off.applied == "qp" and off.margin < 0
    chk = _controller(RDLMPCParams(certify_input="check", certify_ball="beta")).step(obs).certificate
    assert chk.applied == "law"


def test_error_ellipsoids_enter_beta_and_the_set() -> None:
    """beta grows by the neighbours' error radius: beta = (max_n ||z_n|| + sqrt(chi2_4(0.99) lambda_max))^2
    exactly (no margin, floor inactive here); the certificate records chi2_2(0.99) = 9.2103 (scipy's
    quantile, 1e-4), and the true-state set holds the own error ellipsoid (checked on its boundary)."""
    x, z = np.array([0.1, 0.0]), np.array([0.1, 0.0, 0.1, 0.0])
    Sx, Sz = np.diag([4e-6, 1e-6]), 9e-6 * np.eye(2)
    c = _controller(RDLMPCParams())
    obs = LocalObservation(k=0, x_hat=x, z_hat=z, x_cov=Sx, z_cov=(Sz, 0.5 * Sz))
    d = c.step(obs)
    r = np.sqrt(chi2_quantile(0.99, 4) * 9e-6)
    zn = float(np.max(np.linalg.norm(np.tile(z, (20, 1)), axis=1)))
    assert d.certificate.beta == pytest.approx((zn + r) ** 2, rel=1e-12)
    assert d.certificate.chi2 == pytest.approx(9.2103, abs=1e-4)
    t = np.linspace(0, 2 * np.pi, 4000)
    pts = x[:, None] + np.sqrt(d.certificate.chi2) * np.sqrt(Sx) @ np.vstack([np.cos(t), np.sin(t)])
    Qi = np.linalg.inv(d.certificate.Q)
    assert np.max(np.einsum("ik,ij,jk->k", pts, Qi, pts)) <= 1 + 1e-6
    bare = _controller(RDLMPCParams(confidence=0.0)).step(obs).certificate
    assert bare.chi2 == 0.0 and bare.beta == pytest.approx(zn**2, rel=1e-12)


def test_config_errors_name_the_field() -> None:
    for bad in (1.0, -0.1, True, "high"):
        with pytest.raises(ConfigError, match=r"rd_lmpc\.confidence"):
            RDLMPCParams(confidence=bad)
    with pytest.raises(ConfigError, match=r"rd_lmpc\.certify_input"):
        RDLMPCParams(certify_input="maybe")
    with pytest.raises(ConfigError, match=r"rd_lmpc\.feedforward"):
        RDLMPCParams(feedforward=1)


def test_bound_on_a_shifted_ball_is_exact_and_the_centred_ball_is_the_beta_ball() -> None:
    """``ball = (z_c, rho)``: (*) on ``||z - z_c||^2 <= rho`` (``certify_ball = "error"``). p = 1: the dual value
    equals the maximum on 400,001 grid points of ``[z_c - sqrt(rho), z_c + sqrt(rho)]`` plus the stationary
    point (tolerance as in the beta-ball's exactness test, 1e-8 relative); p = 2, 3: an upper bound of 20,000
    sampled z of the shifted ball (1e-12 of the scale). Centred at 0 with rho = beta it is the beta-ball's
    bound (1e-12 relative: the same sums in another order)."""
    rng = np.random.default_rng(17)
    for trial in range(40):
        p = 1 + trial % 3
        P, gamma, alpha, beta, (As, Bs, Ds) = _instance(rng, 2, 1, p, 2)
        M, R = np.eye(2), np.eye(1)
        x, u = rng.normal(size=2), rng.normal(size=1)
        zc, rho = rng.normal(size=p), rng.uniform(1e-4, 2.0)
        cert = InputCertifier((As, Bs, Ds), M, R)
        ex, scale, _ = cert.bound(P, gamma, alpha, beta, x, u, (zc, rho))
        centred = cert.bound(P, gamma, alpha, beta, x, u, (np.zeros(p), beta))[0]
        np.testing.assert_allclose(
            centred, cert.bound(P, gamma, alpha, beta, x, u)[0], rtol=1e-12, atol=1e-12 * float(scale)
        )
        if p == 1:
            Z = zc + np.linspace(-np.sqrt(rho), np.sqrt(rho), 400001)[:, None]
        else:
            W = rng.normal(size=(10000, p))
            W /= np.linalg.norm(W, axis=1)[:, None]
            Z = zc + np.vstack([W, W * rng.uniform(size=(10000, 1)) ** (1 / p)]) * np.sqrt(rho)
        for l in range(2):
            H = Ds[l].T @ P @ Ds[l] - alpha * gamma * np.eye(p)
            zs = -np.linalg.solve(H, Ds[l].T @ P @ (As[l] @ x + Bs[l] @ u))  # the quadratic's stationary point
            Zl = np.vstack([Z, zs[None, :]]) if (zs - zc) @ (zs - zc) <= rho else Z
            brute = _g(P, gamma, alpha, beta, M, R, As[l], Bs[l], Ds[l], x, u, Zl).max()
            big = max(float(scale), abs(brute), 1.0)
            assert ex[l] >= brute - 1e-12 * big
            if p == 1:
                assert ex[l] - brute <= 1e-8 * big, (trial, l, ex[l], brute)


def test_applied_input_satisfies_star_on_the_error_ball() -> None:
    """``certify_ball = "error"``: the applied input (the QP's, interval form) has margin >= 0 on the error ball
    ``||z - z_hat|| <= r_z`` (r_z recorded), and (*) holds at 20,000 sampled z of that ball for both vertices
    (1e-12 of the scale); the input differs from the beta-ball's, which the smaller set lets the QP move."""
    rng = np.random.default_rng(1)
    x, z = np.array([0.02, -0.05]), np.array([0.03, 0.01, -0.02, 0.0])
    obs = LocalObservation(k=0, x_hat=x, z_hat=z, x_cov=1e-6 * np.eye(2), z_cov=(1e-5 * np.eye(2), 1e-5 * np.eye(2)))
    c = _controller(RDLMPCParams(certify_ball="error"))
    d = c.step(obs)
    cert = d.certificate
    assert cert.applied == "qp" and cert.margin >= 0.0
    assert cert.z_radius == pytest.approx(np.sqrt(chi2_quantile(0.99, 4) * 1e-5), rel=1e-12)
    W = rng.normal(size=(10000, 4))
    W /= np.linalg.norm(W, axis=1)[:, None]
    Z = z + np.vstack([W, W * rng.uniform(size=(10000, 1)) ** 0.25]) * cert.z_radius
    scale = InputCertifier(c.lmi._ABD, np.eye(2), np.eye(1)).bound(cert.P, cert.gamma, cert.alpha, cert.beta, x, d.u)[1]
    for v in CHAIN.vertices[1]:
        assert (
            _g(cert.P, cert.gamma, cert.alpha, cert.beta, np.eye(2), np.eye(1), v.A, v.B, v.D, x, d.u, Z).max()
            <= 1e-12 * scale
        )
    assert d.certificate.ball == "error"
    beta_ball = _controller(RDLMPCParams(certify_ball="beta")).step(obs)
    assert not np.array_equal(beta_ball.u, d.u) and beta_ball.certificate.ball == "beta"
    with pytest.raises(ConfigError, match=r"rd_lmpc\.certify_ball"):
        RDLMPCParams(certify_ball="ball")
    # no radius (confidence 0) or no form built for a shifted ball (sdp): the beta-ball, and the certificate says so
    for fallback in ({"confidence": 0.0}, {"certify_input": "sdp"}):
        params = RDLMPCParams(certify_ball="error", **fallback)
        assert not params.error_ball and _controller(params).step(obs).certificate.ball == "beta"


def test_closed_form_interval_is_the_interval_of_the_cones() -> None:
    """``HorizonQP._interval`` (each cone's quadratic in closed form, all vertices at once) against
    :func:`interval_of` of the cones ``_soc_cones`` forms, on the chain's end and middle links, on the beta-ball
    and on shifted balls: the same emptiness and the same ends to 1e-9 relative (the quadratic formula's
    round-off on O(1) data, as above)."""
    from rdlmpc.agents.certinterval import interval_of
    from rdlmpc.agents.horizon_qp import HorizonQP
    from rdlmpc.plant.discrete import discretise
    from rdlmpc.plant.model import ChainSpec

    chain = discretise(ChainSpec(), 0.1)
    rng = np.random.default_rng(8)
    seen = {True: 0, False: 0}
    for i in (0, 1):
        model = chain.nominal[i]
        qp = HorizonQP(
            model,
            np.eye(2),
            np.eye(1),
            0.01 * np.eye(1),
            np.array([4.0]),
            1,
            backend="cvxpy",
            certify=chain.vertices[i],
            cert_form="soc",
        )
        p = model.D.shape[1]
        for _ in range(60):
            G0 = rng.normal(size=(2, 2))
            P = G0 @ G0.T + 0.5 * np.eye(2)
            Pn, G = qp._cert_factor(P)
            x = rng.normal(size=2)
            x /= np.linalg.norm(x)
            ag, beta = 10.0 ** rng.uniform(-3, 0), 10.0 ** rng.uniform(-3, 0)
            s0 = float(x @ Pn @ x) * rng.uniform(0.5, 2.0)
            tau = rng.uniform(0.0, 5.0, size=len(chain.vertices[i]))
            ball = None if rng.uniform() < 0.5 else (rng.normal(size=p) * 0.1, 10.0 ** rng.uniform(-4, -1))
            lo, hi = qp._interval(Pn, G, x, s0, ag, beta, tau, ball)
            rlo, rhi = interval_of(qp._soc_cones(Pn, G, x, s0, ag, beta, tau, ball))
            assert (lo <= hi) == (rlo <= rhi)
            seen[bool(lo <= hi)] += 1
            if lo <= hi:
                assert lo == pytest.approx(rlo, rel=1e-9, abs=1e-12) and hi == pytest.approx(rhi, rel=1e-9, abs=1e-12)
    assert min(seen.values()) >= 10  # both outcomes met


def test_scalar_dual_minimiser_returns_the_array_versions_bits() -> None:
    """``_dual_minimiser`` on Python floats (the chain's sizes) against the array version, bit for bit: exact
    equality, as the paper preset's pinned costs rest on these bits. Random shapes within the scalar path's
    limits, spectra and right-hand sides over many decades, the hard case (``b = 0`` on the top eigenvalue)
    and an input the scalar path hands to the array version (an overflow); both outcomes (the minimiser at the
    left end, found by Newton) met."""
    from rdlmpc.agents import certify

    rng = np.random.default_rng(11)
    newton = at_left = 0
    for trial in range(400):
        L = int(rng.integers(1, 5))
        p = int(rng.integers(1, certify.SCALAR_ROW + 1))
        lam_H = np.sort(rng.normal(size=(L, p)) * 10.0 ** rng.uniform(-3, 3), axis=1)
        bt2 = (rng.normal(size=(L, p)) * 10.0 ** rng.uniform(-6, 3)) ** 2
        if trial % 7 == 0:
            bt2[:, -1] = 0.0
        if trial % 50 == 1:
            bt2[0, 0] = 1e300  # b / d**3 overflows on the scalar path: the array version answers
        beta = float(10.0 ** rng.uniform(-6, 4))
        lam, d = certify._dual_minimiser(lam_H, bt2, beta)
        ref_lam, ref_d = certify._dual_minimiser_array(lam_H, bt2, beta)
        assert lam.tobytes() == ref_lam.tobytes() and d.tobytes() == ref_d.tobytes()
        assert lam.shape == (L,) and d.shape == (L, p)
        lo = np.maximum(lam_H[:, -1], 0.0)
        left = np.maximum(lo + certify.POLE_OFFSET * np.maximum(1.0, np.abs(lo)), np.nextafter(lam_H[:, -1], np.inf))
        newton += int(np.sum(lam != left))
        at_left += int(np.sum(lam == left))
    assert min(newton, at_left) >= 20


@pytest.mark.parametrize("steps", [None, 1, 2])
def test_written_out_newton_iterations_return_the_array_versions_bits(steps, monkeypatch) -> None:
    """The dual's Newton iterations written out for two and four neighbour states (``certify._newton2``,
    ``_newton4``) against the array version, bit for bit, on spectra and right-hand sides over many decades with
    the hard case (``b = 0`` on the top eigenvalue); with the iterations cut to 1 and 2 the unconverged end (``d``
    at the last iterate) is met too."""
    from rdlmpc.agents import certify

    if steps is not None:
        monkeypatch.setattr(certify, "NEWTON_STEPS", steps)
    rng = np.random.default_rng(12)
    unconverged = 0
    for trial in range(300):
        L, p = int(rng.integers(1, 4)), (2, 4)[trial % 2]
        lam_H = np.sort(rng.normal(size=(L, p)) * 10.0 ** rng.uniform(-3, 3), axis=1)
        bt2 = (rng.normal(size=(L, p)) * 10.0 ** rng.uniform(-6, 3)) ** 2
        if trial % 7 == 0:
            bt2[:, -1] = 0.0
        beta = float(10.0 ** rng.uniform(-6, 4))
        lam, d = certify._dual_minimiser_scalar(lam_H.tolist(), bt2.tolist(), beta)
        ref_lam, ref_d = certify._dual_minimiser_array(lam_H, bt2, beta)
        assert np.array(lam).tobytes() == ref_lam.tobytes() and np.array(d).tobytes() == ref_d.tobytes()
        unconverged += int(np.sum(np.sum(bt2 / ref_d**2, axis=1) > beta * (1.0 + certify.NEWTON_RTOL)))
    assert unconverged > 0 or steps is None


def test_scalar_interval_ends_return_the_array_versions_bits() -> None:
    """The certified interval's ends on Python floats (``certinterval.interval_ends``, the chain's sizes) against
    the array version, bit for bit (exact equality: the QP's bounds, so the paper preset's pinned costs, rest on
    them): random terms of every shape the scalar path takes, with no neighbours (``p = 0``), multipliers below
    the admissible one, negative, and at the top eigenvalue (moved just right of it), no room (``rr <= 0``) and
    a negative discriminant; both outcomes met."""
    from rdlmpc.agents import certinterval as hq

    rng = np.random.default_rng(12)
    seen = {True: 0, False: 0}
    for trial in range(600):
        L, n, p = int(rng.integers(1, 5)), int(rng.integers(1, 5)), int(rng.integers(0, 5))
        sc = 10.0 ** rng.uniform(-3, 1)
        GB, gc = rng.normal(size=(L, n)), rng.normal(size=(L, n)) * sc
        yB, yc = rng.normal(size=(L, p)), rng.normal(size=(L, p)) * sc
        lam = np.sort(rng.normal(size=(L, p)), axis=1)
        tau = rng.uniform(-1.0, 3.0, size=L)
        if trial % 40 == 3 and p:
            lam[0, -1] = tau[0] = 0.5  # tau on the pole: the multiplier is moved right of it
        s0, beta = float(10.0 ** rng.uniform(-2, 1)), float(10.0 ** rng.uniform(-3, 0))
        got = hq.interval_ends(GB, gc, yB, yc, lam, tau, 1.0, s0, beta)
        ref = hq.interval_ends_array(GB, gc, yB, yc, lam, tau, 1.0, s0, beta)
        assert np.array(got).tobytes() == np.array(ref).tobytes()
        kept = hq.interval_ends(GB, gc, yB, yc, lam, tau, 1.0, s0, beta, hq.fixed_rows(GB, yB))  # the QP's call
        assert np.array(kept).tobytes() == np.array(ref).tobytes()
        seen[bool(got[0] <= got[1])] += 1
    assert min(seen.values()) >= 50


def test_row_sum_is_numpys_row_reduction() -> None:
    """``lapack.row_sum`` (the scalar paths' sum) against ``np.add.reduce(..., axis=1)`` of freshly computed
    stacked rows, as the step makes them: the same bits for every row length it takes (0 to ``ROW_SUM_MAX``) and
    up to 16 rows, on terms over 16 decades of both signs (where the order of the additions shows)."""
    from rdlmpc.agents.lapack import ROW_SUM_MAX, row_sum

    rng = np.random.default_rng(13)
    for _ in range(3000):
        L, p = int(rng.integers(1, 17)), int(rng.integers(0, ROW_SUM_MAX + 1))
        a = rng.normal(size=(L, p)) * 10.0 ** rng.uniform(-8, 8, size=(L, p))
        rows = a / rng.normal(size=(L, p)) ** 2  # a new array from a ufunc, as bt2 / d**2 is
        ref = np.add.reduce(rows, axis=1)
        assert np.array([row_sum(r) for r in rows.tolist()]).tobytes() == ref.tobytes()


def test_scalar_bound_returns_the_array_versions_bits() -> None:
    """:meth:`InputCertifier.bound` on Python floats (the chain's sizes) against its array version, bit for bit
    (excess, scale, multipliers): on the beta-ball and on shifted balls, states and inputs over many decades, for a
    link with one neighbour and one with two."""
    from rdlmpc.agents.lmi import stack_vertices

    rng = np.random.default_rng(12)
    for i in (0, 1):
        cert = InputCertifier(stack_vertices(CHAIN.vertices[i]), np.eye(2), np.eye(1))
        p = cert.Ds.shape[2]
        for trial in range(60):
            G = rng.normal(size=(2, 2))
            P = (G @ G.T + 0.1 * np.eye(2)) * 10.0 ** rng.uniform(-1, 3)
            gamma, alpha, beta = rng.uniform(0.1, 50), rng.uniform(0, 3), float(10.0 ** rng.uniform(-5, 1))
            x, u = rng.normal(size=2) * 10.0 ** rng.uniform(-4, 1), rng.normal(size=1) * 10.0 ** rng.uniform(-4, 1)
            ball = None if trial % 3 == 0 else (rng.normal(size=p) * 0.1, float(10.0 ** rng.uniform(-6, -1)))
            got = cert.bound(P, gamma, alpha, beta, x, u, ball)
            Ps, lam_H, c, bt2, radius, xPx, xMx = cert._terms(P, gamma, alpha, x, u, ball)
            stage = float(xMx + u @ cert.R @ u)
            want = cert._bound_array(c @ Ps, c, lam_H, bt2, radius, xPx, stage, gamma, alpha, beta, ball)
            assert all(g.tobytes() == w.tobytes() for g, w in zip(got, want)), (i, trial, got, want)
