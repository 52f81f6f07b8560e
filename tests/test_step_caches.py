"""The control step's caches (issue 15): a hit gives the bits the uncached computation gives, and a changed
input (one entry moved by one ulp, or written in place) is recomputed, never served stale.

Pure maths, no network and no solver: every comparison is ``np.array_equal`` (bit for bit), because each
cache keeps the result of the very operations the uncached path performs.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rdlmpc.agents import lapack
from rdlmpc.agents.base import LocalObservation, all_finite, any_nonzero
from rdlmpc.agents.certify import InputCertifier
from rdlmpc.agents.dkf import DistributedKalmanFilter, NeighbourEstimate, filtered, filtered_cov
from rdlmpc.agents.horizon_qp import HorizonQP
from rdlmpc.agents.lmi import AgentLMI, _block_groups, _input_slack, _input_terms, _min_eigs, _scale
from rdlmpc.agents.modelerror import combined_root, combined_shape, shape_root
from rdlmpc.agents.rdlmpc import RDLMPCController, error_bounds
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec

CHAIN = discretise(ChainSpec(), 0.1)


def _ulp(a: np.ndarray, at: tuple[int, ...]) -> np.ndarray:
    """``a`` with one entry moved to the next float: the smallest change a key must see."""
    b = np.array(a, dtype=float)
    b[at] = np.nextafter(b[at], np.inf)
    return b


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    G = rng.normal(size=(n, n))
    return G @ G.T + 0.1 * np.eye(n)


def test_lapack_wrappers_are_np_linalg_bit_for_bit_and_raise_as_it_does() -> None:
    """Same gufuncs, same signatures: the same bits on random symmetric, stacked and SPD inputs; a matrix that
    is not positive definite (Cholesky) and a NaN (eigvalsh) raise LinAlgError as np.linalg does."""
    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 11):
        S = rng.normal(size=(3, n, n))
        S = S + S.transpose(0, 2, 1)
        assert np.array_equal(lapack.eigvalsh(S), np.linalg.eigvalsh(S))
        assert np.array_equal(lapack.eigvalsh(S[0]), np.linalg.eigvalsh(S[0]))
        for got, ref in zip(lapack.eigh(S[1]), np.linalg.eigh(S[1])):
            assert np.array_equal(got, ref)
        A = _spd(rng, n)
        assert np.array_equal(lapack.cholesky(A), np.linalg.cholesky(A))
        E = rng.normal(size=(n, n))
        assert lapack.norm2(E) == float(np.linalg.norm(E, 2))
    with pytest.raises(np.linalg.LinAlgError), pytest.warns(RuntimeWarning):
        lapack.cholesky(-np.eye(3))
    with pytest.raises(np.linalg.LinAlgError), pytest.warns(RuntimeWarning):
        lapack.eigvalsh(np.full((3, 3), np.nan))


def test_certifier_hit_equals_a_fresh_certifier_and_a_changed_x_or_P_is_recomputed() -> None:
    """The (P, x) and ball-centre terms kept between the law's and the QP's input: every call equals a fresh
    certifier's; x, P and the centre moved by one ulp, and x and the centre written in place, are seen."""
    rng = np.random.default_rng(1)
    ABD = (rng.normal(size=(2, 2, 2)), rng.normal(size=(2, 2, 1)), rng.normal(size=(2, 2, 4)))
    M, R = np.eye(2), np.eye(1)
    P, x = _spd(rng, 2), rng.normal(size=2)
    cached = InputCertifier(ABD, M, R)

    def check(P: np.ndarray, x: np.ndarray, u: np.ndarray, ball=None) -> None:
        got = cached.bound(P, 2.0, 0.3, 0.5, x, u, ball)
        ref = InputCertifier(ABD, M, R).bound(P, 2.0, 0.3, 0.5, x.copy(), u, ball)
        assert all(np.array_equal(a, b) for a, b in zip(got, ref))

    for u in (rng.normal(size=1), rng.normal(size=1)):  # the second call hits (P, x)
        check(P, x, u)
    check(P, _ulp(x, (0,)), np.ones(1))
    check(_ulp(P, (0, 1)), x, np.ones(1))
    x[1] += 0.25  # in place: the same object, other bits
    check(P, x, np.ones(1))
    check(P, x, np.ones(1), (rng.normal(size=4), 0.01))
    zc = rng.normal(size=4)
    for u in (np.ones(1), -np.ones(1)):  # the second call hits the ball's centre
        check(P, x, u, (zc, 0.01))
    check(_spd(rng, 2), x, np.ones(1), (zc, 0.01))  # the same centre at another P: V' z_c recomputed
    check(P, x, np.ones(1), (_ulp(zc, (2,)), 0.01))
    zc[0] += 0.5  # in place
    check(P, x, np.ones(1), (zc, 0.01))


def _bare_controller() -> RDLMPCController:
    """Link 1's controller without a QP (``horizon = 0``) nor the certified input: the pieces these tests call."""
    return RDLMPCController(
        CHAIN.nominal[1],
        CHAIN.vertices[1],
        np.array([1.0]),
        RDLMPCParams(backend="cvxpy", horizon=0, certify_input="off"),
    )


def test_error_bounds_and_the_scale_keep_their_values_per_covariance() -> None:
    """``error_bounds`` (E, r_z) and the LMI's ``||E||_2`` kept per covariance pattern: each call equals the
    uncached functions, a covariance moved by one ulp gives their value at it, and a cycle of patterns (the
    converged filter's) is served from the cache with the same bits."""
    ctrl = _bare_controller()
    rng = np.random.default_rng(2)
    covs = [(1e-6 * _spd(rng, 2), (1e-5 * _spd(rng, 2), 1e-5 * _spd(rng, 2))) for _ in range(2)]
    covs.append((_ulp(covs[0][0], (1, 1)), covs[0][1]))
    covs.append((covs[0][0], (covs[0][1][0], _ulp(covs[0][1][1], (0, 0)))))
    x = np.array([0.02, -0.05])
    for X, Z in covs + covs:  # the second round hits every pattern
        obs = LocalObservation(k=0, x_hat=x, z_hat=np.zeros(4), x_cov=X, z_cov=Z)
        (E, r), (E0, r0) = ctrl.error_bounds(obs), error_bounds(X, Z, ctrl.chi2_x, ctrl.chi2_z, 2)
        assert np.array_equal(E, E0) and r == r0
        assert ctrl.lmi._scale(x, E) == _scale(x, E0)
    assert len(ctrl._errs) == 4


def test_qp_factor_of_P_is_recomputed_when_P_changes() -> None:
    """HorizonQP's ``(P + P')/2`` and its Cholesky factor, kept per P: equal to the direct computation, and
    recomputed after a one-ulp change and after P is written in place."""
    qp = HorizonQP(CHAIN.nominal[1], np.eye(2), np.eye(1), np.eye(1), np.array([1.0]), 3, backend="cvxpy")
    rng = np.random.default_rng(3)
    P = _spd(rng, 2)
    for Pk in (P, P, _ulp(P, (1, 0)), P):
        Pn, G = qp._cert_factor(Pk)
        ref = 0.5 * (Pk + Pk.T)
        assert np.array_equal(Pn, ref) and np.array_equal(G, np.linalg.cholesky(ref).T)
    P[0, 0] *= 2.0
    assert np.array_equal(qp._cert_factor(P)[0], 0.5 * (P + P.T))


def _step_uncached(f: DistributedKalmanFilter, y, u, nbs) -> None:
    """The update with the caches emptied first: the uncached arithmetic."""
    f._riccati.clear()
    f._pairs.clear()
    f.update(y, u, nbs)


def test_dkf_caches_give_the_uncached_bits_over_a_cycle_and_see_a_changed_neighbour() -> None:
    """Two filters fed the same data, one with its caches emptied before every call: the same bits at every
    step, while the covariances converge (the cache then hits) and after a neighbour's covariance moves by
    one ulp (it must miss). The filtered pair equals ``filtered`` and ``filtered_cov``."""
    m = CHAIN.nominal[1]
    Qw, Rv = np.diag([1e-4, 3e-4]), np.array([[2e-4]])
    make = lambda: DistributedKalmanFilter(m, Qw, Rv, (Rv, Rv), np.zeros(2), 1e-2 * np.eye(2))  # noqa: E731
    cached, plain = make(), make()
    rng = np.random.default_rng(4)
    S_nb = (1e-3 * np.eye(2), 2e-3 * np.eye(2))
    hits = 0
    for k in range(400):
        if k == 300:
            S_nb = (S_nb[0], _ulp(S_nb[1], (0, 1)))
        nbs = tuple(NeighbourEstimate(rng.normal(size=2), rng.normal(size=1), S) for S in S_nb)
        y, u = rng.normal(size=1), rng.normal(size=1)
        x, X = cached.filtered_pair(y)
        assert np.array_equal(x, filtered(plain.own.x_prior, plain.own.sigma, plain.own.innovation(y), m.C, Rv))
        assert np.array_equal(X, filtered_cov(plain.own.sigma, m.C, Rv))
        for b, nb in enumerate(nbs):
            z, Z = cached.neighbour_filtered_pair(b, nb)
            assert np.array_equal(z, plain.neighbour_filtered(b, nb))
            assert np.array_equal(Z, plain.neighbour_filtered_cov(b, nb))
        before = len(cached._riccati)
        cached.update(y, u, nbs)
        hits += len(cached._riccati) == before
        _step_uncached(plain, y, u, nbs)
        assert np.array_equal(cached.x_prior, plain.x_prior) and np.array_equal(cached.sigma, plain.sigma)
    assert hits > 100  # the converged covariances were served from the cache
    with pytest.raises(ValueError):  # what the cache hands out again is read-only
        cached.sigma[0, 0] = 1.0


def test_certifier_sees_a_changed_alpha_gamma_or_radius_at_the_same_x_and_centre() -> None:
    """The shift ``Lambda_0 - alpha gamma`` and ``alpha gamma V' z_c`` kept between the law's and the QP's input: a
    call at another ``alpha``, ``gamma`` or ball radius (the same ``P``, ``x`` and centre) equals a fresh
    certifier's, as do the calls after it at the first values."""
    rng = np.random.default_rng(8)
    ABD = (rng.normal(size=(2, 2, 2)), rng.normal(size=(2, 2, 1)), rng.normal(size=(2, 2, 4)))
    M, R = np.eye(2), np.eye(1)
    P, x, zc = _spd(rng, 2), rng.normal(size=2), rng.normal(size=4)
    cached = InputCertifier(ABD, M, R)
    for gamma, alpha, ball in ((2.0, 0.3, None), (2.0, 0.3, (zc, 0.01)), (2.0, np.nextafter(0.3, 1.0), (zc, 0.01)),
                               (3.0, 0.3, (zc, 0.01)), (2.0, 0.3, (zc, 0.02)), (2.0, 0.3, (zc, 0.01)),
                               (2.0, 0.3, None)):  # fmt: skip
        for u in (np.ones(1), -0.5 * np.ones(1)):  # the second input hits (P, x, centre, shift)
            got = cached.bound(P, gamma, alpha, 0.5, x, u, ball)
            ref = InputCertifier(ABD, M, R).bound(P, gamma, alpha, 0.5, x, u, ball)
            assert all(a.tobytes() == b.tobytes() for a, b in zip(got, ref)), (gamma, alpha, ball)
            ref_lam = InputCertifier(ABD, M, R).multipliers(P, gamma, alpha, 0.5, x, u, ball)
            assert cached.multipliers(P, gamma, alpha, 0.5, x, u, ball).tobytes() == ref_lam.tobytes()


def test_multipliers_are_the_bounds_lam() -> None:
    """``multipliers`` skips the bound but not its multipliers: the same bits as ``bound(...)[2]``, and ``margin``
    those of ``-max bound(...)[0]``, on the beta-ball and on a shifted ball, with and without neighbours."""
    rng = np.random.default_rng(6)
    for p in (0, 1, 4):
        ABD = (rng.normal(size=(2, 2, 2)), rng.normal(size=(2, 2, 1)), rng.normal(size=(2, 2, p)))
        cert = InputCertifier(ABD, np.eye(2), np.eye(1))
        for trial in range(20):
            P, x, u = _spd(rng, 2), rng.normal(size=2), rng.normal(size=1)
            ball = None if trial % 2 else (rng.normal(size=p), rng.uniform(0, 0.1))
            args = (P, rng.uniform(0.1, 5), rng.uniform(0, 3), rng.uniform(0.01, 3), x, u, ball)
            assert np.array_equal(cert.multipliers(*args), InputCertifier(ABD, np.eye(2), np.eye(1)).bound(*args)[2])
            want = -float(np.max(InputCertifier(ABD, np.eye(2), np.eye(1)).bound(*args)[0]))
            assert np.float64(cert.margin(*args)).tobytes() == np.float64(want).tobytes()  # margin: no arrays


def _recheck_eigs_keyed_by_alpha_beta(lmi, sol, x, ab: float, beta: float, E=None) -> tuple[float, ...]:
    """What :meth:`AgentLMI.recheck` computed before its template stopped depending on ``alpha beta`` and before its
    blocks shared one flat array: the template built at this ``alpha beta`` (``(1 - alpha beta) Q`` inside it),
    each block filled and scaled on its own."""
    n = lmi.n
    e0, dec, _ = _block_groups(
        lmi._ABD, lmi.M_half, lmi.R_half, sol.Q, sol.Y, sol.K, sol.gamma, np.zeros(n), 0.0, ab, np.inf,
        lmi.u_max**2, None, sol.containment_multiplier,
    )  # fmt: skip
    s = max(float(np.linalg.norm(x)), 0.0 if E is None else float(np.linalg.norm(E, 2)), 1e-12)
    (iz, t_dec), t_e0 = lmi._scaling
    e0 = e0.copy()
    e0[0, 1 + n :] = e0[1 + n :, 0] = x
    if E is not None:
        e0[1 + n :, 1 : 1 + n], e0[1 : 1 + n, 1 + n :] = E, E.T
    t = s**t_e0
    e0 *= np.outer(t, t)
    dec = dec.copy()
    dec[:, iz, iz] = ab / beta
    t = s**t_dec
    dec *= np.outer(t, t)
    a, k = _input_terms(sol.Q, sol.Y, sol.K)
    return _min_eigs((e0, dec, _input_slack(a, k, beta, lmi.u_max)))[0]


def test_recheck_template_hit_gives_the_bits_of_one_built_at_this_alpha_beta() -> None:
    """The re-check's template is kept per solution whatever ``alpha beta`` (a reused solution's moves by an ulp
    from step to step): each re-check, hit or fresh, gives the eigenvalues of the template built at its own
    ``alpha beta``, bit for bit; a solution with ``Q`` one ulp away builds its own."""
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), np.array([4.0]))  # solves nothing here
    rng = np.random.default_rng(5)
    Q = 0.05 * _spd(rng, 2)
    sol = lmi._result(True, "optimal", 1.5, Q, rng.normal(size=(1, 2)) * 0.01, rng.normal(size=(1, 4)) * 0.01,
                      7.0, 0.014, (), 0.0, 0.13)  # fmt: skip
    ab = 7.0 * 0.014
    for ab_k, x, beta in ((ab, np.array([0.08, -0.03]), 0.014), (np.nextafter(ab, 1.0), np.array([0.07, -0.02]),
                          0.015), (np.nextafter(ab, 0.0), np.array([0.05, 0.01]), 0.012)):  # fmt: skip
        got = lmi.recheck(sol, x, ab_k, beta)
        assert got.lmi_min_eig == _recheck_eigs_keyed_by_alpha_beta(lmi, sol, x, ab_k, beta)
    moved = replace(sol, Q=_ulp(Q, (0, 0)))
    got = lmi.recheck(moved, x, ab, beta)
    assert got.lmi_min_eig == _recheck_eigs_keyed_by_alpha_beta(lmi, moved, x, ab, beta)


def test_recheck_in_one_flat_array_gives_the_bits_of_the_blocks_one_by_one() -> None:
    """The re-check's blocks filled, scaled and measured in one flat array (:class:`~rdlmpc.agents.lmi._RecheckLayout`)
    give the eigenvalues of each block filled and scaled on its own, bit for bit, with and without an error
    ellipsoid ``E``, with and without a feed-forward ``K``."""
    rng = np.random.default_rng(11)
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), np.array([4.0]))  # solves nothing here
    for trial in range(20):
        sol = lmi._result(True, "optimal", rng.uniform(0.5, 3), 0.05 * _spd(rng, 2), rng.normal(size=(1, 2)) * 0.01,
                          rng.normal(size=(1, 4)) * 0.01 * (trial % 3 > 0), 7.0, 0.014, (), 0.0,
                          rng.uniform(0, 0.5))  # fmt: skip
        x = rng.normal(size=2) * 10.0 ** rng.uniform(-3, 0)
        E = None if trial % 2 else rng.normal(size=(2, 2)) * 10.0 ** rng.uniform(-3, 0)
        ab, beta = rng.uniform(0.01, 0.5), rng.uniform(1e-4, 1.0)
        got = lmi.recheck(sol, x, ab, beta, E)
        assert got.lmi_min_eig == _recheck_eigs_keyed_by_alpha_beta(lmi, sol, x, ab, beta, E), trial


@pytest.mark.parametrize("n, p, m, L", [(2, 4, 1, 2), (3, 2, 2, 3), (1, 0, 1, 1)])
def test_recheck_layout_puts_each_entry_where_the_blocks_have_it(n: int, p: int, m: int, L: int) -> None:
    """:class:`~rdlmpc.agents.lmi._RecheckLayout` on other sizes: its fill of ``x``, ``E``, the ``(x, x)`` block and
    ``alpha I`` and its congruence products land on the entries the per-block assignments and ``np.outer(t, t)``
    give, bit for bit."""
    from rdlmpc.agents.lmi import _RecheckLayout

    rng = np.random.default_rng(13)
    k, d = 1 + 2 * n, 3 * n + p + m
    ones = lambda c, e: np.full(c, float(e))  # noqa: E731
    t_e0 = np.concatenate((ones(1 + n, 0), ones(n, -1)))
    t_dec = np.concatenate((ones(n, -1), ones(p, 1), ones(2 * n + m, -1)))
    lay = _RecheckLayout(n, p, L, t_e0, t_dec)
    e0, dec = rng.normal(size=(k, k)), rng.normal(size=(L, d, d))
    x, E, W, alpha, s = rng.normal(size=n), rng.normal(size=(n, n)), rng.normal(size=(n, n)), 0.3, 0.07
    for with_E in (True, False):
        want_e0, want_dec = e0.copy(), dec.copy()
        want_e0[0, 1 + n :] = want_e0[1 + n :, 0] = x
        if with_E:
            want_e0[1 + n :, 1 : 1 + n], want_e0[1 : 1 + n, 1 + n :] = E, E.T
        want_dec[:, :n, :n] = W
        want_dec[:, np.arange(n, n + p), np.arange(n, n + p)] = alpha
        t = s**t_e0
        want_e0 *= np.outer(t, t)
        t = s**t_dec
        want_dec *= np.outer(t, t)
        buf = np.concatenate((e0.ravel(), dec.ravel()))
        vertex = W.ravel().tolist() + [alpha] * p
        xs = x.tolist()
        head = xs + xs + (E.ravel().tolist() * 2 if with_E else [])
        buf[lay.fill_xe if with_E else lay.fill_x] = head + vertex * L
        t = s**lay.exponents
        buf *= t[lay.rows] * t[lay.cols]
        assert buf.tobytes() == np.concatenate((want_e0.ravel(), want_dec.ravel())).tobytes()


def test_lapack_reductions_are_numpys() -> None:
    """``all_finite``, ``any_nonzero`` and ``norm`` give what ``np.all(np.isfinite)``, ``np.any`` and
    ``np.linalg.norm`` give (a NaN and an inf included; ``norm`` bit for bit)."""
    rng = np.random.default_rng(6)
    for a in (rng.normal(size=(2, 2)), np.zeros(3), np.array([0.0, np.nan]), np.array([[np.inf, 1.0]]), np.zeros(0)):
        assert all_finite(a) == bool(np.all(np.isfinite(a)))
        assert any_nonzero(a) == bool(np.any(a))
    for n in (1, 2, 5, 40):
        v = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8)
        assert lapack.norm(v) == float(np.linalg.norm(v))
    M = rng.normal(size=(3, 2))
    assert lapack.norm(M) == float(np.linalg.norm(M)) and lapack.norm([3.0, 4.0]) == 5.0  # a matrix, a list


def test_combined_root_is_shape_root_of_combined_shape() -> None:
    """The 2 x 2 path of the certified set's ``E`` on floats gives the bits of the numpy expression it replaces,
    on random covariances and shapes, a zero shape, a zero covariance and both zero."""
    rng = np.random.default_rng(7)
    cases = [
        (_spd(rng, 2) * 10.0 ** rng.integers(-8, 0), _spd(rng, 2) * 10.0 ** rng.integers(-8, 0)) for _ in range(50)
    ]
    cases += [(_spd(rng, 2), np.zeros((2, 2))), (np.zeros((2, 2)), _spd(rng, 2)), (np.zeros((2, 2)),) * 2]
    for sigma, pi in cases:
        for chi2 in (5.991, 0.5):
            assert np.array_equal(combined_root(chi2, sigma, pi), shape_root(combined_shape(chi2, sigma, pi)))


def _given(cls: type, rng: np.random.Generator) -> dict:
    """Every field of a step's dataclass given (the certificate's and the observation's optional ones partly)."""
    if cls.__name__ == "LMICertificate":
        return dict(gamma=1.5, Q=_spd(rng, 2), F=rng.normal(size=(1, 2)), K=rng.normal(size=(1, 4)), alpha=0.2,
                    beta=0.7, status="reused", fallback=False, solver_status="reused", lmi_min_eig=(0.1, 0.2, 0.3),
                    lmi_names=("a", "b", "c"), solve_time=0.0, margin=0.01, Y=rng.normal(size=(1, 2)))  # fmt: skip
    if cls.__name__ == "LocalObservation":
        return dict(k=3, x_hat=rng.normal(size=2), z_hat=rng.normal(size=4), neighbour_plans=(np.zeros((0, 2)),) * 2,
                    neighbour_q_lmax=(1.0, 2.0), x_cov=_spd(rng, 2), z_cov=(_spd(rng, 2),) * 2)  # fmt: skip
    if cls.__name__ == "QPSolution":
        return dict(ok=True, status="optimal", u=rng.normal(size=(20, 1)), x=rng.normal(size=(21, 2)), solve_time=1e-5)
    return dict(u=rng.normal(size=1), plan=rng.normal(size=(20, 2)), qp_status="optimal")


@pytest.mark.parametrize(
    "make, cls",
    [
        ("base.certificate", "base.LMICertificate"),
        ("base.local_observation", "base.LocalObservation"),
        ("base.control_decision", "base.ControlDecision"),
        ("horizon_qp._qp_solution", "horizon_qp.QPSolution"),
    ],
)
def test_makers_give_the_dataclass_built_by_its_constructor(make: str, cls: str) -> None:
    """``base.certificate``, ``local_observation``, ``control_decision`` and the dense QP's solution (the step's
    dataclasses without the frozen dataclass's ``__init__``, ``base.frozen_maker``) give the object the constructor
    gives: every field equal, the defaults where none is given, still frozen; a missing or an unknown field raises
    the constructor's TypeError."""
    import dataclasses
    import importlib

    def named(name: str):
        module, attr = name.split(".")
        return getattr(importlib.import_module(f"rdlmpc.agents.{module}"), attr)

    make, cls = named(make), named(cls)
    given = _given(cls, np.random.default_rng(9))
    got, want = make(**given), cls(**given)
    assert type(got) is cls
    for f in dataclasses.fields(cls):
        a, b = getattr(got, f.name), getattr(want, f.name)
        assert type(a) is type(b) and np.array_equal(a, b, equal_nan=True) if isinstance(a, np.ndarray) else a == b, (
            f.name
        )
    assert got.__dict__.keys() == want.__dict__.keys()
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(got, dataclasses.fields(cls)[0].name, 2.0)
    first = dataclasses.fields(cls)[0].name
    with pytest.raises(TypeError):
        make(**{k: v for k, v in given.items() if k != first})
    with pytest.raises(TypeError):
        make(**given, colour="red")


def test_z_ahead_is_predict_neighbours() -> None:
    """The controller's ``z_ahead`` (the step's ``predict_neighbours(obs, H + 1)``, whose first ``H`` rows are the
    step's ``z_pred``) gives the bits of ``predict_neighbours`` at ``H`` and ``H + 1`` for plans shorter than, as long
    as and longer than the horizon, none and one of the wrong width; another observation or size is computed."""
    from rdlmpc.agents.base import predict_neighbours

    H, dims = 5, (2, 2)
    rng = np.random.default_rng(10)
    ctl = _bare_controller()  # z_ahead does not depend on the controller's QP
    for rows in (0, 1, 2, H - 1, H, H + 1, H + 3):
        for other in (np.zeros((0, 2)), rng.normal(size=(rows, 3)), rng.normal(size=(H + 2, 2))):
            obs = LocalObservation(k=0, x_hat=np.zeros(2), z_hat=rng.normal(size=4),
                                   neighbour_plans=(rng.normal(size=(rows, 2)), other))  # fmt: skip
            ahead = predict_neighbours(obs, H + 1, dims)
            assert np.array_equal(ahead[:H], predict_neighbours(obs, H, dims))
            ctl._ahead = (obs, dims, ahead)
            assert np.array_equal(ctl.z_ahead(obs, H, dims), predict_neighbours(obs, H + 1, dims)[1:])
            assert ctl.z_ahead(obs, H, dims).base is ahead  # the kept rows
            other_obs = replace(obs)
            assert np.array_equal(ctl.z_ahead(other_obs, H, dims), ahead[1:])
            assert ctl.z_ahead(other_obs, H, dims).base is not ahead
            assert ctl.z_ahead(obs, H - 1, dims).shape == (H - 1, 4)


def test_the_scale_without_the_svd_is_the_scale() -> None:
    """``AgentLMI._scale`` skips ``||E||_2`` when ``||x_hat||`` exceeds ``||E||_F`` (with its slack): the value is
    still :func:`lmi._scale`'s, bit for bit, for estimates far above, just above, at and below ``||E||_2`` and
    ``||E||_F`` (ties within an ulp), rank-one and zero ``E``, a NaN in either, and a 3 x 3 ``E``."""
    ctrl = _bare_controller()
    rng = np.random.default_rng(11)
    Es = [rng.normal(size=(2, 2)) * 10.0 ** rng.integers(-6, 2) for _ in range(30)]
    Es += [
        np.outer([1.0, 2.0], [1.0, 2.0]),
        np.zeros((2, 2)),
        np.array([[np.nan, 0.0], [0.0, 1.0]]),
        rng.normal(size=(3, 3)),
    ]
    for E in Es:
        e2, ef = (float(np.linalg.norm(E, 2)), float(np.linalg.norm(E))) if all_finite(E) else (1.0, 1.0)
        for r in (0.0, 0.5, e2, ef, ef * (1 + 1e-9), ef * (1 + 2e-9), 3.0 * ef, np.nan):
            for t in (np.nextafter(r, 0.0), r, np.nextafter(r, np.inf)):
                x = np.array([t, 0.0]) if E.shape == (2, 2) else np.array([0.0, t, 0.0])
                if not all_finite(E):  # the SVD fails: both raise np.linalg's error
                    with pytest.raises(np.linalg.LinAlgError), pytest.warns(RuntimeWarning, match="invalid value"):
                        _scale(x, E)
                    with pytest.raises(np.linalg.LinAlgError), pytest.warns(RuntimeWarning, match="invalid value"):
                        ctrl.lmi._scale(x, E)  # lapack's direct call warns before np.linalg's raises (lapack.py)
                    continue
                got, want = ctrl.lmi._scale(x, E), _scale(x, E)
                assert got == want or (np.isnan(got) and np.isnan(want)), (E, t)


def test_a_maker_is_refused_for_a_dataclass_whose_init_does_more_than_set_its_fields() -> None:
    """``base.frozen_maker`` skips ``__init__``: a ``__post_init__`` (a check, a derived field) or a mutable dataclass
    would be silently skipped too, so it refuses them when the maker is made."""
    import dataclasses

    from rdlmpc.agents.base import frozen_maker

    @dataclasses.dataclass(frozen=True)
    class Checked:
        x: float

        def __post_init__(self) -> None:
            if self.x < 0:
                raise ValueError("x < 0")

    @dataclasses.dataclass
    class Mutable:
        x: float

    for cls in (Checked, Mutable):
        with pytest.raises(TypeError, match="frozen_maker"):
            frozen_maker(cls)
