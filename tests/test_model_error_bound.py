"""The estimation-error bound under model uncertainty (issue 24; docs/modelling.md, "The estimation error
under model uncertainty"): the set arithmetic, the recursion against brute force, the true state inside
the certified set where the model error dominates the noise, and the filter unchanged without model error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are
from scipy.stats import binom

from rdlmpc.agents.dkf import DistributedKalmanFilter, NeighbourEstimate
from rdlmpc.agents.modelerror import chi2_quantile, combined_shape, hull_shape, minkowski_outer
from rdlmpc.agents.reference import simulate
from rdlmpc.launch.containment import in_error_set, recheck_containment
from rdlmpc.launch.replay import RECHECK_TOL
from rdlmpc.plant.discrete import AgentModel
from rdlmpc.plant.uncertainty import NoiseSpec, UncertaintySpec
from rdlmpc.protocol.config import preset

pytestmark = pytest.mark.timeout(300)

EPS = np.finfo(float).eps
#: Round-off of ``v' S^+ v <= 1`` for the small matrices here: a few ulps per term of the products, times
#: the conditioning of the shape the pseudo-inverse is taken of (at most ~1e6 in these draws).
ROUND = 1e3 * EPS
CONFIDENCE = 0.99


def _psd(rng, n, rank=None):
    a = rng.standard_normal((n, rank or n))
    return a @ a.T


def _in_ellipsoid(S, v, rtol=ROUND):
    """``v`` in ``Ell(S)``: in the range of ``S`` and ``v' S^+ v <= 1``, up to ``rtol`` (relative to ``|v|``)."""
    w = np.linalg.lstsq(S, v, rcond=None)[0]  # a solution of S w = v
    resid = np.linalg.norm(S @ w - v)
    scale = max(1.0, float(np.linalg.norm(v)), float(np.abs(S).max()))
    return resid <= 1e3 * rtol * scale and float(v @ w) <= 1.0 + rtol * scale


# -- the set arithmetic -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_the_minkowski_bound_holds_every_sampled_sum_and_the_support_functions(seed):
    """Points of ``Ell(S_1) + ... + Ell(S_k)`` (on each boundary) are in ``Ell(minkowski_outer)``; for every
    direction the support functions satisfy ``sum_i sqrt(a'S_i a) <= sqrt(a'Sa)`` (the proof, sampled).
    Tolerance: :data:`ROUND` (round-off of the small products and of the solve)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    shapes = [_psd(rng, n), _psd(rng, n, rank=1), 1e-3 * _psd(rng, n), np.zeros((n, n))]
    S = minkowski_outer(shapes)
    halves = [np.linalg.cholesky(s + 1e-300 * np.eye(n)) if np.linalg.matrix_rank(s) == n else None for s in shapes]
    for _ in range(400):
        v = np.zeros(n)
        for s, h in zip(shapes, halves):
            w = rng.standard_normal(n)
            w /= np.linalg.norm(w)
            if h is not None:
                v += h @ w
            elif s.any():  # rank one: s = a a', Ell(s) = [-a, a]
                a = np.sqrt(np.trace(s)) * np.linalg.eigh(s)[1][:, -1]
                v += rng.uniform(-1, 1) * a
        assert _in_ellipsoid(S, v)
        a = rng.standard_normal(n)
        lhs = sum(np.sqrt(max(a @ s @ a, 0.0)) for s in shapes)
        assert lhs <= np.sqrt(a @ S @ a) * (1 + ROUND)


def test_the_trace_of_the_two_shape_bound_is_least_at_the_stated_t():
    """``(1 + 1/t) S_1 + (1 + t) S_2`` has its least trace at ``t = sqrt(tr S_1 / tr S_2)``, which is
    what :func:`minkowski_outer` uses: every other ``t`` on a fine grid gives a trace no smaller
    (tolerance: a few ulps of the trace)."""
    rng = np.random.default_rng(3)
    S1, S2 = _psd(rng, 3), 0.1 * _psd(rng, 3)
    best = np.trace(minkowski_outer([S1, S2]))
    t_star = np.sqrt(np.trace(S1) / np.trace(S2))
    assert np.trace((1 + 1 / t_star) * S1 + (1 + t_star) * S2) == pytest.approx(best, rel=1e-14)
    for t in np.geomspace(t_star / 100, t_star * 100, 401):
        assert np.trace((1 + 1 / t) * S1 + (1 + t) * S2) >= best * (1 - 10 * EPS)


@pytest.mark.parametrize("L", [2, 3, 5])
def test_the_hull_bound_holds_every_convex_combination(L):
    """``conv{delta_l}`` in ``Ell(hull_shape)`` for sampled simplex weights (vertices, edges, interior);
    for two vertices symmetric about the origin the shape is the segment's own ``h h'``. Tolerance ROUND."""
    rng = np.random.default_rng(L)
    for n in (2, 3, 4):
        D = rng.standard_normal((L, n))
        W = hull_shape(D)
        assert np.trace(W) <= np.trace(D.T @ D) * (1 + ROUND)  # never looser than sum delta delta'
        weights = [np.eye(L)[l] for l in range(L)] + list(rng.dirichlet(np.ones(L), size=300))
        weights += list(rng.dirichlet(0.05 * np.ones(L), size=300))  # near the edges
        for lam in weights:
            assert _in_ellipsoid(W, lam @ D)
    h = rng.standard_normal(3)
    assert np.array_equal(hull_shape(np.array([h, -h])), minkowski_outer([np.zeros((3, 3)), np.outer(h, h)]))


# -- filter loops on hand-built uncertain systems ---------------------------------------------------------------
@dataclasses.dataclass
class Net:
    """A network of uncertain discrete agents: ``x_i+ = A_i(l) x_i + B_i(l) u_i + D_i(l) z_i + w_i``."""

    A: list  # per agent, (L, n, n)
    B: list  # (L, n, m)
    D: list  # (L, n, p): the stacked couplings, in neighbour order
    C: list
    nbrs: list
    x0: list

    def model(self, i, lam):
        nb = self.nbrs[i]
        return AgentModel(
            A=np.tensordot(lam, self.A[i], 1),
            B=np.tensordot(lam, self.B[i], 1),
            D=np.tensordot(lam, self.D[i], 1),
            C=self.C[i],
            neighbours=nb,
            neighbour_dims=tuple(self.A[j].shape[1] for j in nb),
        )

    def vertices(self, i):
        L = self.A[i].shape[0]
        return tuple(self.model(i, np.eye(L)[l]) for l in range(L))

    def nominal(self, i):
        L = self.A[i].shape[0]
        return self.model(i, np.full(L, 1.0 / L))


def _one_agent(rng, n, m, ny, L, spread):
    A0 = rng.standard_normal((n, n))
    A0 *= 0.95 / max(abs(np.linalg.eigvals(A0)))
    A = np.array([A0 + spread * rng.standard_normal((n, n)) for _ in range(L)])
    B0 = rng.standard_normal((n, m))
    B = np.array([B0 * (1 + spread * rng.standard_normal()) for _ in range(L)])
    return A, B, rng.standard_normal((ny, n))


def carts(mass=(1.0, 2.0), Ts=0.1):
    """Two carts joined by a spring-damper (the issue's file), Euler-discretised, each mass a vertex pair."""
    A, B, D = [], [], []
    for _ in range(2):
        Av, Bv, Dv = [], [], []
        for mm in mass:
            Av.append(np.eye(2) + Ts * np.array([[0.0, 1.0], [-1.0 / mm, -0.4 / mm]]))
            Bv.append(Ts * np.array([[0.0], [1.0 / mm]]))
            Dv.append(Ts * np.array([[0.0, 0.0], [1.0 / mm, 0.4 / mm]]))
        A.append(np.array(Av)), B.append(np.array(Bv)), D.append(np.array(Dv))
    C = [np.array([[1.0, 0.0]])] * 2
    return Net(A, B, D, C, [(1,), (0,)], [np.array([0.5, 0.0]), np.array([-0.3, 0.0])])


def systems():
    rng = np.random.default_rng(11)
    A, B, C = _one_agent(rng, 2, 1, 1, 2, 0.08)
    yield "2-state, 2 vertices", Net([A], [B], [np.zeros((2, 2, 0))], [C], [()], [np.array([1.0, -0.5])])
    A, B, C = _one_agent(rng, 3, 1, 2, 3, 0.05)
    yield "3-state, 3 vertices", Net([A], [B], [np.zeros((3, 3, 0))], [C], [()], [np.array([0.5, 0.2, -0.4])])
    yield "two carts", carts()


#: Amplitude of the sinusoid added to the stabilising input: without it the state decays to the noise's
#: level, and the model error (proportional to the state) with it.
DITHER = 0.5


def run_filters(net: Net, T: int, q: float, r: float, kind: str, seed: int, x0_sd: float = 1e-2):
    """The DKFs of ``net`` in closed loop with a decentralised LQR of each nominal model on ``x(k|k)`` plus a
    sinusoid (:data:`DITHER`),
    the parameter switching between vertices every tick (``kind = "switching"``) or uniform on the simplex.
    Yields per tick and agent ``(e, e_prior, Sigma(k|k), Pi(k|k), Pi(k|k-1), x_hat)`` with ``e`` the true
    filtered error and ``e_prior`` the true prior error. The true ``x(0)`` is the filters' ``x(0|-1)`` plus
    a draw of standard deviation ``x0_sd`` (their prior's, ``Sigma(0|-1) = 1e-4 I``)."""
    rng = np.random.default_rng(seed)
    N = len(net.A)
    filt, K = [], []
    for i in range(N):
        nom = net.nominal(i)
        n, ny = nom.A.shape[0], nom.C.shape[0]
        Rn = [r * np.eye(net.C[j].shape[0]) for j in net.nbrs[i]]
        filt.append(
            DistributedKalmanFilter(
                nom,
                q * np.eye(n),
                r * np.eye(ny),
                tuple(Rn),
                net.x0[i],
                1e-4 * np.eye(n),
                C_neighbours=tuple(net.C[j] for j in net.nbrs[i]),
                vertices=net.vertices(i),
                confidence=CONFIDENCE,
            )
        )
        P = solve_discrete_are(nom.A, nom.B, np.eye(n), np.eye(nom.B.shape[1]))
        K.append(np.linalg.solve(nom.B.T @ P @ nom.B + np.eye(nom.B.shape[1]), nom.B.T @ P @ nom.A))
    x = [np.array(x0, dtype=float) + x0_sd * rng.standard_normal(len(x0)) for x0 in net.x0]
    for k in range(T):
        ys = [net.C[i] @ x[i] + np.sqrt(r) * rng.standard_normal(net.C[i].shape[0]) for i in range(N)]
        sent = [
            NeighbourEstimate(f.x_prior.copy(), f.innovation(ys[i]), f.sigma.copy(), f.pi.copy())
            for i, f in enumerate(filt)
        ]
        rows, us = [], []
        for i, f in enumerate(filt):
            xh, S_f, P_f = f.filtered_sets(ys[i])
            rows.append((x[i] - xh, x[i] - f.x_prior, S_f, P_f, f.pi.copy(), xh))
            us.append(-K[i] @ xh + DITHER * np.sin(0.3 * k + i))  # keeps x of order 1: the model error with it
        yield rows
        for i, f in enumerate(filt):
            f.update(ys[i], us[i], tuple(sent[j] for j in net.nbrs[i]))
        nxt = []
        for i in range(N):
            L = net.A[i].shape[0]
            lam = np.eye(L)[rng.integers(L)] if kind == "switching" else rng.dirichlet(np.ones(L))
            m = net.model(i, lam)
            z = np.concatenate([x[j] for j in net.nbrs[i]]) if net.nbrs[i] else np.zeros(0)
            nxt.append(
                m.A @ x[i] + m.B @ us[i] + (m.D @ z if z.size else 0.0) + np.sqrt(q) * rng.standard_normal(len(x[i]))
            )
        x = nxt


@pytest.mark.parametrize("kind", ["switching", "random"])
@pytest.mark.parametrize("name,net", list(systems()))
def test_without_noise_the_true_error_is_inside_pi_at_every_step(name, net, kind):
    """Brute force: noise off (and the initial state known), the true prior and filtered errors are the
    model-error part alone, so each must lie in ``Ell(Pi(k|k-1))`` and ``Ell(Pi(k|k))`` at every step,
    exactly (no probability; tolerance :data:`ROUND`). The same run keeps the estimate bounded (no drift),
    where the filter without the bound loses the gain."""
    seen = 0
    for rows in run_filters(net, T=150, q=0.0, r=0.0, kind=kind, seed=5, x0_sd=0.0):
        for e, e_prior, _, P_f, P_prior, _ in rows:
            assert _in_ellipsoid(P_prior, e_prior), (name, seen)
            assert _in_ellipsoid(P_f, e), (name, seen)
            seen += 1
    # the bound is not vacuous: Pi's radius stays of the order of the state's (the loop is stable)
    assert np.sqrt(np.linalg.eigvalsh(P_f).max()) < 1.0


@pytest.mark.parametrize("kind", ["switching", "random"])
@pytest.mark.parametrize("name,net", list(systems()))
def test_with_noise_the_true_state_is_in_its_error_set_at_the_stated_confidence(name, net, kind):
    """Noise small against the model error (variance 1e-6 against a spread of several per cent of the
    state per tick): the true ``x(k)`` is in ``{x_hat + E w}``, ``E E'`` the combined shape, on at least the
    stated confidence of the agent-ticks, less a binomial tolerance (the 1e-3 quantile of Binomial(n, c):
    a correct set at exactly confidence c fails this with probability 1e-3). NEES against the combined
    shape: its median is at most 1 (inside), a sanity check on the scale, not a distribution test."""
    q = r = 1e-6
    nees, inside, total = [], 0, 0
    for rows in run_filters(net, T=200, q=q, r=r, kind=kind, seed=7):
        for e, _, S_f, P_f, _, _ in rows:
            EE = combined_shape(chi2_quantile(CONFIDENCE, len(e)), S_f, P_f)
            v = float(e @ np.linalg.solve(EE, e))
            nees.append(v)
            inside += v <= 1.0 + ROUND
            total += 1
    assert inside >= binom.ppf(1e-3, total, CONFIDENCE), (name, inside, total)
    assert np.median(nees) <= 1.0


def test_without_model_error_pi_stays_zero_and_the_filter_is_the_old_one_bit_for_bit():
    """Every vertex the nominal model: ``Pi`` stays exactly 0 and the filter (estimates, covariances, gains)
    is bit for bit the one built without vertices (the old filter); no tolerance: the same operations."""
    rng = np.random.default_rng(2)
    net = carts(mass=(1.5, 1.5))
    new, old = _pair_filters(net), _pair_filters(net, bounded=False)
    assert not new[0].uncertain
    for _ in range(60):
        ys = [rng.standard_normal(1) for _ in range(2)]
        us = [rng.standard_normal(1) for _ in range(2)]
        outs = []
        for fs in (new, old):
            sent = [
                NeighbourEstimate(f.x_prior.copy(), f.innovation(ys[i]), f.sigma.copy(), f.pi.copy())
                for i, f in enumerate(fs)
            ]
            got = [f.filtered_sets(ys[i]) + f.neighbour_filtered_sets(0, sent[1 - i]) for i, f in enumerate(fs)]
            for i, f in enumerate(fs):
                f.update(ys[i], us[i], (sent[1 - i],))
            outs.append([g + (f.x_prior, f.sigma, f.pi) for g, f in zip(got, fs)])
        for a, b in zip(*outs):
            for u, v in zip(a, b):
                assert u.tobytes() == v.tobytes()
        assert not new[0].pi.any() and not new[1].pi.any()


# -- the closed loop with the certificate --------------------------------------------------------------------
def _kbm(**noise):
    cfg = preset("kbm")
    sc = dataclasses.replace(
        cfg.scenario,
        uncertainty=UncertaintySpec(kind="switching", hold=1),
        noise=NoiseSpec(**noise) if noise else cfg.scenario.noise,
    )
    return cfg, sc


@pytest.mark.parametrize("noise", [{}, {"process": 0.0, "measurement": 0.0}], ids=["preset-noise", "no-noise"])
def test_kbm_the_true_state_is_inside_the_certified_set_and_replay_rechecks_the_containment(noise):
    """The kbm preset, the parameter switching between its vertices every tick (the model error dominates
    the preset's noise of variance 1e-10): the true state is in the certified set ``x'Q^-1x <= 1`` on at
    least the stated confidence of the ticks (binomial 1e-3 tolerance, as above), and with zero noise too
    (the gain no longer collapses). The recorded error shape and multiplier re-check the containment block
    of every certified step (replay's :func:`recheck_containment`, tolerance RECHECK_TOL), and the true
    state is in the recorded error set (:func:`in_error_set`) on as many ticks."""
    cfg, sc = _kbm(**noise)
    tr = simulate(sc, "rd-lmpc", cfg.method_params)
    inside = in_set = total = 0
    for k, row in enumerate(tr.certificates):
        c = row[0]
        if c.status not in ("optimal", "reused"):
            continue
        x = tr.x[k]
        total += 1
        inside += float(x @ np.linalg.solve(c.Q, x)) <= 1.0 + 1e-9
        assert recheck_containment(c) >= -RECHECK_TOL
        in_set += in_error_set(c, x)
    assert total >= 0.9 * len(tr.certificates)
    floor = binom.ppf(1e-3, total, cfg.rd_lmpc.confidence)
    assert inside >= floor and in_set >= floor, (inside, in_set, total)


def test_the_closed_form_square_root_of_a_2x2_shape():
    """``modelerror.shape_root`` (closed form for 2 x 2) squares back to the shape and is symmetric PSD,
    for well-conditioned, near-singular and singular shapes; tolerance: ~10 ulps of the shape's size
    (one square root and a handful of products), sqrt(eps) relative for the singular ones' null direction."""
    from rdlmpc.agents.modelerror import shape_root

    rng = np.random.default_rng(4)
    for S in [_psd(rng, 2) for _ in range(50)] + [_psd(rng, 2, rank=1) for _ in range(20)] + [np.zeros((2, 2))]:
        R = shape_root(S)
        assert np.array_equal(R, R.T) and np.linalg.eigvalsh(R).min() >= -np.sqrt(EPS) * max(1.0, np.abs(R).max())
        np.testing.assert_allclose(R @ R, S, rtol=0, atol=1e-14 * max(1.0, np.abs(S).max()))


CARTS = """
[run]
method = "rd-lmpc"
Ts = 0.1
duration = 5.0
[system]
time = "continuous"
[uncertainty]
kind = "%s"
hold = 1
[[agent]]
name = "r0"
A = [[[0.0, 1.0], [-0.5, -0.2]], [[0.0, 1.0], [-0.25, -0.1]]]
B = [[[0.0], [1.0]], [[0.0], [0.5]]]
C = [[1.0, 0.0]]
u_max = [2.0]
x0 = [0.5, 0.0]
[[agent]]
name = "r1"
A = [[[0.0, 1.0], [-0.5, -0.2]], [[0.0, 1.0], [-0.25, -0.1]]]
B = [[[0.0], [1.0]], [[0.0], [0.5]]]
C = [[1.0, 0.0]]
u_max = [2.0]
x0 = [-0.3, 0.0]
[[coupling]]
from = "r1"
to = "r0"
A = [[[0.0, 0.0], [0.5, 0.2]], [[0.0, 0.0], [0.25, 0.1]]]
[[coupling]]
from = "r0"
to = "r1"
A = [[[0.0, 0.0], [0.5, 0.2]], [[0.0, 0.0], [0.25, 0.1]]]
"""


@pytest.mark.parametrize("kind", ["switching", "random"])
def test_two_carts_the_true_state_is_inside_the_certified_set(kind, tmp_path):
    """The issue's two carts (continuous time, each mass in [1, 2] kg, position sensed), the parameter
    switching between vertices (or uniform on the simplex) every tick: on every certified agent-tick the
    true state is in the certified set on at least the stated confidence (binomial 1e-3 tolerance, as
    above; before issue 24: 68 % at 0.99 with the default lambda(t)), and in the recorded error set. This
    includes the continuous-time residual the hull does not bound (docs/modelling.md)."""
    from rdlmpc.protocol.config import load

    path = tmp_path / "carts.toml"
    path.write_text(CARTS % kind)
    cfg = load(str(path))
    tr = simulate(cfg.scenario, "rd-lmpc", cfg.method_params)
    sl = tr.system.state_slices
    inside = in_set = total = 0
    for k, row in enumerate(tr.certificates):
        for i, c in enumerate(row):
            if c is None or c.status not in ("optimal", "reused"):
                continue
            x = tr.x[k, sl[i]]
            total += 1
            inside += float(x @ np.linalg.solve(c.Q, x)) <= 1.0 + 1e-9
            in_set += in_error_set(c, x)
    assert total >= 50
    floor = binom.ppf(1e-3, total, cfg.rd_lmpc.confidence)
    assert inside >= floor and in_set >= floor, (inside, in_set, total)


def test_the_two_state_one_output_update_is_the_general_formula():
    """``filtered_sets``' Python-float path for (n, n_y) = (2, 1) against the formula in numpy (Joseph form,
    gain on Sigma + Pi / chi2), random data; tolerance 1e-13 relative: the same operations in another order."""
    from rdlmpc.agents.dkf import filtered_sets

    rng = np.random.default_rng(8)
    for _ in range(100):
        S, P, C = _psd(rng, 2), _psd(rng, 2), rng.standard_normal((1, 2))
        R, x, e, chi2 = np.array([[rng.uniform(0.01, 1)]]), rng.standard_normal(2), rng.standard_normal(1), 9.21
        Sg = S + P / chi2
        G = Sg @ C.T @ np.linalg.inv(C @ Sg @ C.T + R)
        M = np.eye(2) - G @ C
        want = (x + G @ e, M @ S @ M.T + G @ R @ G.T, M @ P @ M.T, G)
        for got, ref in zip(filtered_sets(x, S, P, e, C, R, chi2), want):
            np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13 * np.abs(ref).max())


def _coupled_pair(x0: list[np.ndarray]) -> Net:
    """Two links (masses 1 and 2) coupled through each other's position, each measuring its own position."""
    A = np.array([np.eye(2) + 0.1 * np.array([[0.0, 1.0], [-1.0 / mm, -0.4 / mm]]) for mm in (1.0, 2.0)])
    B = np.array([0.1 * np.array([[0.0], [1.0 / mm]]) for mm in (1.0, 2.0)])
    D = np.array([0.1 * np.array([[0.0, 0.0], [0.5 / mm, 0.0]]) for mm in (1.0, 2.0)])  # acts on the position
    return Net([A, A], [B, B], [D, D], [np.array([[1.0, 0.0]])] * 2, [(1,), (0,)], x0)


def _pair_filters(net: Net, bounded: bool = True) -> list[DistributedKalmanFilter]:
    """Each link's filter of a two-link net (:func:`_coupled_pair`, :func:`carts`), with its model-error bound (its
    vertices) or, ``bounded`` False, without (the filter before the bound)."""
    return [
        DistributedKalmanFilter(
            net.nominal(i),
            1e-6 * np.eye(2),
            1e-6 * np.eye(1),
            (1e-6 * np.eye(1),),
            net.x0[i],
            1e-4 * np.eye(2),
            C_neighbours=(net.C[1 - i],),
            vertices=net.vertices(i) if bounded else (),
        )
        for i in range(2)
    ]


def test_the_two_state_model_error_step_is_the_general_one():
    """``_model_error_step``'s Python-float path (two states, one output, the neighbours' residuals zero: the
    chain's links) against the numpy path on the same data: a 2-agent net coupled through the measured state
    only, 60 steps; tolerance 1e-12 relative (the same formulas in another order, through 60 steps of a
    contracting recursion)."""
    net = _coupled_pair([np.array([0.5, 0.0]), np.array([-0.3, 0.1])])
    runs = []
    for fast in (True, False):
        fs = _pair_filters(net)
        for f in fs:
            assert f._fast2
            f._fast2 = fast
        r = np.random.default_rng(1)
        out = []
        for _ in range(60):
            ys = [r.standard_normal(1) for _ in range(2)]
            us = [r.standard_normal(1) for _ in range(2)]
            sent = [
                NeighbourEstimate(f.x_prior.copy(), f.innovation(ys[i]), f.sigma.copy(), f.pi.copy())
                for i, f in enumerate(fs)
            ]
            for i, f in enumerate(fs):
                f.update(ys[i], us[i], (sent[1 - i],))
            out.append([(f.x_prior.copy(), f.sigma.copy(), f.pi.copy()) for f in fs])
        runs.append(out)
    assert runs[0][-1][0][2].any()  # the model error is bounded, so the paths were exercised
    for a, b in zip(*runs):
        for fa, fb in zip(a, b):
            for u, v in zip(fa, fb):
                np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12 * np.abs(v).max())


def generated(seed: int, Ts: float = 0.1) -> Net:
    """A system of :mod:`~rdlmpc.plant.generate` (masses, springs, lags, unstable modes, random graphs, sensors
    and vertex counts) as a :class:`Net` of its discretised vertices: nobody tuned the filter for it."""
    from rdlmpc.plant.discrete import discretise
    from rdlmpc.plant.generate import random_system

    system = random_system(seed)
    d = discretise(system, Ts)
    stack = lambda vs, f: np.array([getattr(v, f) for v in vs])  # noqa: E731
    return Net(
        [stack(vs, "A") for vs in d.vertices],
        [stack(vs, "B") for vs in d.vertices],
        [stack(vs, "D") for vs in d.vertices],
        [vs[0].C for vs in d.vertices],
        [tuple(vs[0].neighbours) for vs in d.vertices],
        [np.asarray(a.x0, dtype=float) for a in system.agents],
    )


@pytest.mark.parametrize("kind", ["switching", "random"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_on_generated_systems_without_noise_the_true_error_is_inside_pi_at_every_step(seed, kind):
    """The brute-force containment of the hand-built systems above, on generated ones (several agents,
    directed graphs, 2-4 vertices, partial sensors): with noise off every true prior and filtered error lies in
    its ``Ell(Pi)`` at every step, exactly (tolerance :data:`ROUND`). 60 ticks: the decentralised LQR of the test
    loop need not stabilise a coupled unstable system, and the containment must hold either way."""
    net = generated(seed)
    seen = 0
    for rows in run_filters(net, T=60, q=0.0, r=0.0, kind=kind, seed=5, x0_sd=0.0):
        for e, e_prior, _, P_f, P_prior, xh in rows:
            # the true error is a difference of two computed states: its round-off, ~eps |x| per operation, is
            # allowed as a ball of radius ROUND max(1, |x|) added to Ell(Pi) (Ell(S) + ball(d) lies in
            # Ell(2 S + 2 d^2 I)); it matters where Pi is still ~1e-35 (an agent at rest in its first ticks)
            d2 = (ROUND * max(1.0, float(np.linalg.norm(xh)))) ** 2 * np.eye(len(e))
            assert _in_ellipsoid(2 * P_prior + 2 * d2, e_prior), (seed, seen)
            assert _in_ellipsoid(2 * P_f + 2 * d2, e), (seed, seen)
            seen += 1
    assert seen == 60 * len(net.A)


def test_the_float_kernels_give_numpys_bits():
    """``dkf2x1.predict`` and ``dkf2x1.deltas`` against the numpy expressions they replace, exactly (no tolerance:
    they keep numpy's matrix-vector products and replace only its products by one-element vectors, which are
    single IEEE products added to a zero, and its sums, in numpy's order), random data of the chain's shapes, and
    with zero entries and negative factors (numpy's ``0 * -1`` is ``+0``)."""
    from rdlmpc.agents import dkf2x1

    rng = np.random.default_rng(12)
    for p in (0, 2, 4):
        for n in range(60):
            A, B, L, e, x, u = (rng.standard_normal(s) for s in ((2, 2), (2, 1), (2, 1), 1, 2, 1))
            if n % 3 == 0:  # signed zeros: zero rows and entries, negative input and innovations
                A[0], B[0], L[0], u, e = 0.0, 0.0, 0.0, -abs(u), -abs(e)
            nbs = [NeighbourEstimate(rng.standard_normal(2), rng.standard_normal(1), np.eye(2)) for _ in range(p // 2)]
            A_ij, L_ij = [rng.standard_normal((2, 2)) for _ in nbs], [rng.standard_normal((2, 1)) for _ in nbs]
            if n % 3 == 0:
                for Aij, Lij, nb in zip(A_ij, L_ij, nbs):
                    Aij[0], Lij[0], nb.innovation[:] = 0.0, 0.0, -abs(nb.innovation)
            want = A @ x + B @ u + L @ e
            for Aij, Lij, nb in zip(A_ij, L_ij, nbs):
                want = want + Aij @ nb.x_prior + Lij @ nb.innovation
            B2, L2 = tuple(B[:, 0].tolist()), tuple(tuple(Lij[:, 0].tolist()) for Lij in L_ij)
            got = dkf2x1.predict(A, x, B2, float(u[0]), L, float(e[0]), tuple(A_ij), L2, tuple(nbs))
            assert got.tobytes() == want.tobytes()
            dA, dB, dD, z = (rng.standard_normal(s) for s in ((2, 2, 2), (2, 2, 1), (2, 2, p), p))
            if n % 3 == 0:
                dA[:, 0], dB[:, 0], dD[:, 0] = 0.0, 0.0, 0.0
            want = dA @ x + dB @ u
            if p:
                want = want + dD @ z
            got = np.array(dkf2x1.deltas(dA, dB[:, :, 0].tolist(), dD, x, float(u[0]), z))
            assert got.tobytes() == want.tobytes()


def test_the_floats_the_filter_keeps_are_its_arrays():
    """The float path keeps the floats of its own covariance and model-error shape beside the arrays, by their
    identity: a filter whose arrays are replaced by copies after every step (so it unpacks them again) gives the
    same bits as one that keeps them, 40 steps of a 2-agent net; and what it keeps is read-only."""
    net = _coupled_pair([np.array([0.5, 0.0])] * 2)
    runs = []
    for copied in (False, True):
        fs = _pair_filters(net)
        r, out = np.random.default_rng(3), []
        for _ in range(40):
            ys, us = [r.standard_normal(1) for _ in range(2)], [r.standard_normal(1) for _ in range(2)]
            sent = [NeighbourEstimate(f.x_prior, f.innovation(ys[i]), f.sigma, f.pi) for i, f in enumerate(fs)]
            for i, f in enumerate(fs):
                f.filtered_sets(ys[i])
                f.update(ys[i], us[i], (sent[1 - i],))
                if copied:
                    f.own.x_prior, f.own.sigma, f.pi = f.own.x_prior.copy(), f.own.sigma.copy(), f.pi.copy()
            out.append(b"".join(a.tobytes() for f in fs for a in (f.x_prior, f.sigma, f.pi)))
        runs.append((out, fs))
    (kept, fs), (copied, _) = runs
    assert fs[0].pi.any() and kept == copied
    for a in (fs[0].x_prior, fs[0].sigma, fs[0].pi):
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 1.0
