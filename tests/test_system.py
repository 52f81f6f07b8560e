"""The general system description: validation, the file form, and every method on any system (no network).

Hypothesis draws small systems (2-5 agents, random directed graphs, dimensions and vertex counts),
built to be stabilisable: each agent's vertices are a stable-ish random ``A`` plus a small spread,
with a full-rank ``B``, and couplings small against the agents' own dynamics.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rdlmpc.agents.cmpc import CentralizedMPC
from rdlmpc.agents.cmpc_params import CMPCParams
from rdlmpc.agents.dkf import DistributedKalmanFilter, KalmanPredictor, NeighbourEstimate
from rdlmpc.agents.lmi import AgentLMI, lmi_blocks
from rdlmpc.agents.methods import MethodParams
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.plant import Scenario
from rdlmpc.plant.system import Agent, Coupling, System, system_from_tables
from rdlmpc.plant.uncertainty import NoiseSpec, UncertaintySpec, realise
from rdlmpc.plant.validate import ConfigError

TS = 0.1


# -- helpers -------------------------------------------------------------------------------------
def random_system(
    seed: int,
    n_agents: int,
    *,
    time: str = "discrete",
    max_nx: int = 3,
    max_nu: int = 2,
    max_L: int = 3,
    p_edge: float = 0.5,
    coupling: float = 0.05,
) -> System:
    """A stabilisable random system: per agent a contraction-ish ``A`` (spectral norm ~0.9-1.05), a
    full-column-rank ``B`` with ``n_u <= n_x``, a vertex spread of 5 %, and random small couplings."""
    rng = np.random.default_rng(seed)
    agents = []
    dims = []
    for i in range(n_agents):
        n = int(rng.integers(1, max_nx + 1))
        m = int(rng.integers(1, min(max_nu, n) + 1))
        L = int(rng.integers(1, max_L + 1))
        base = rng.normal(size=(n, n))
        base *= rng.uniform(0.9, 1.05) / max(np.linalg.norm(base, 2), 1e-9)
        if time == "continuous":
            base = base - np.eye(n) * rng.uniform(0.0, 0.5)
        A = [base + 0.05 * rng.normal(size=(n, n)) for _ in range(L)]
        B = rng.normal(size=(n, m))
        while np.linalg.matrix_rank(B) < m:
            B = rng.normal(size=(n, m))
        ny = int(rng.integers(1, n + 1))
        C = rng.normal(size=(ny, n))
        agents.append(
            Agent(
                name=f"a{i}",
                A=A,
                B=B,
                C=C,
                M=np.eye(n),
                R=0.1 * np.eye(m),
                u_max=list(rng.uniform(1.0, 3.0, m)),
                x0=list(rng.uniform(-0.5, 0.5, n)),
            )
        )
        dims.append((n, L))
    couplings = []
    for i in range(n_agents):
        for j in range(n_agents):
            if i != j and rng.random() < p_edge:
                ni, Li = dims[i]
                nj, _ = dims[j]
                per_vertex = rng.random() < 0.5 and Li > 1
                A = [coupling * rng.normal(size=(ni, nj)) for _ in range(Li if per_vertex else 1)]
                couplings.append(Coupling(src=f"a{j}", dst=f"a{i}", A=A if per_vertex else A[0]))
    return System(agents=tuple(agents), couplings=tuple(couplings), time=time)


# -- validation: one line that names the field ---------------------------------------------------
def _tables(**over):
    t = {
        "system": {"time": "discrete"},
        "agent": [
            {
                "name": "a0",
                "A": [[[1.0, 0.1], [0.0, 0.95]], [[1.0, 0.1], [0.0, 0.5]]],
                "B": [[0.0], [0.1]],
                "C": [[1.0, 0.0]],
                "M": [[1.0, 0.0], [0.0, 0.1]],
                "R": [[0.01]],
                "u_max": [1.0],
                "x0": [0.2, 0.0],
            },
            {"name": "a1", "A": [[0.9]], "B": [[1.0]], "u_max": 1.0, "x0": [0.1]},
        ],
        "coupling": [{"from": "a1", "to": "a0", "A": [[0.0], [0.1]]}],
    }
    for k, v in over.items():
        t[k] = v
    return t


def test_the_issue_example_parses_and_round_trips() -> None:
    s = system_from_tables(_tables())
    assert [a.n_x for a in s.agents] == [2, 1] and s.agents[0].n_vertices == 2 and s.agents[1].n_vertices == 1
    assert s.neighbours(0) == (1,) and s.neighbours(1) == ()  # directed: a1 -> a0 only
    assert s.n_whole_vertices == 2
    back = System.from_dict(s.to_dict())
    for a, b in zip(s.agents, back.agents):
        for key in ("A", "B"):
            assert all(np.array_equal(x, y) for x, y in zip(getattr(a, key), getattr(b, key)))
        for key in ("C", "M", "R", "u_max", "x0"):
            assert np.array_equal(getattr(a, key), getattr(b, key))
    assert np.array_equal(back.coupling(0, 1), s.coupling(0, 1))


def _agent(**kw):
    d = _tables()["agent"][0]
    d = {**d, **kw}
    return _tables(agent=[d, _tables()["agent"][1]])


@pytest.mark.parametrize(
    "tables, message",
    [
        (_agent(B=[[0.0, 1.0, 2.0]]), r"^agent\['a0'\]\.B: expected shape \(2, any\), got \(1, 3\)$"),
        (_agent(M=[[1.0, 0.0], [0.0, -0.1]]), r"^agent\['a0'\]\.M: must be positive semidefinite"),
        (_agent(M=[[1.0, 0.5], [0.0, 1.0]]), r"^agent\['a0'\]\.M: must be symmetric$"),
        (_agent(R=[[0.0]]), r"^agent\['a0'\]\.R: must be positive definite"),
        (_agent(u_max=[-1.0]), r"^agent\['a0'\]\.u_max: input bounds must be > 0"),
        (_agent(x0=[0.2]), r"^agent\['a0'\]\.x0: expected 2 values, got 1$"),
        (_agent(C=[[1.0, 0.0], [2.0, 0.0]]), r"^agent\['a0'\]\.C: rows must be linearly independent"),
        (_agent(A=[[1.0, 0.1]]), r"^agent\['a0'\]\.A: expected a square matrix"),
        (_agent(colour="red"), r"^agent\[0\]\.colour: unknown key"),
        (
            _tables(coupling=[{"from": "zz", "to": "a0", "A": [[0.0], [0.1]]}]),
            r"^coupling\[0\]\.from: no agent named 'zz'",
        ),
        (
            _tables(coupling=[{"from": "a1", "to": "a0", "A": [[0.0, 1.0], [0.1, 1.0]]}]),
            r"^coupling\[0\]\.A: expected shape \(2, 1\), got \(2, 2\)$",
        ),
        (
            _tables(coupling=[{"from": "a0", "to": "a0", "A": [[0.0, 0.0], [0.0, 0.0]]}]),
            r"^coupling\[0\]: a coupling from "
            r"'a0' to itself",
        ),
        (_tables(system={"time": "sometimes"}), r"^system\.time: expected one of"),
        (
            _agent(uncertainty={"kind": "constant", "weights": [0.5, 0.6]}),
            r"^agent\['a0'\]\.uncertainty\.weights: must "
            r"sum to 1",
        ),
    ],
)
def test_bad_system_files_get_one_line_naming_the_field(tables, message) -> None:
    with pytest.raises(ConfigError, match=message) as exc:
        system_from_tables(tables)
    assert "\n" not in str(exc.value)


def test_weights_for_another_vertex_count_are_refused() -> None:
    s = system_from_tables(_tables())
    with pytest.raises(ConfigError, match=r"^uncertainty\.weights: 3 weights given, but an agent has 2 vertices"):
        realise(s, UncertaintySpec(kind="constant", weights=(0.2, 0.3, 0.5)), NoiseSpec(), 10, TS, 0)


# -- the chain is one System ---------------------------------------------------------------------
def test_chain_generator_gives_the_paper_models() -> None:
    """The chain's System has eq. 37's matrices: A_ii(+-1), B_i, A_ij, and M = I, R = 1, |u| <= 4."""
    s = ChainSpec().system()
    assert s.time == "continuous" and s.n_agents == 3 and s.n_whole_vertices == 8
    a = s.agents[1]
    np.testing.assert_array_equal(a.A[0], [[0.0, 0.8], [-0.4, 0.0]])
    np.testing.assert_array_equal(a.A[1], [[0.0, 1.2], [-0.4, 0.0]])
    np.testing.assert_array_equal(a.B[0], [[0.0], [1.0]])
    assert s.neighbours(1) == (0, 2)
    np.testing.assert_array_equal(s.coupling(1, 0), [[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(a.M, np.eye(2))
    assert a.u_max.tolist() == [4.0]


def test_random_uncertainty_weights_are_the_papers_alpha() -> None:
    """Two-vertex agents: lambda = ((1 - alpha) / 2, (1 + alpha) / 2) with alpha ~ U[-1, 1] per hold, exactly."""
    s = ChainSpec().system()
    d = realise(s, UncertaintySpec(kind="random", hold=5), NoiseSpec(), 40, TS, seed=3)
    lam = d.weights.reshape(40, 3, 2)
    np.testing.assert_array_equal(lam.sum(axis=2), np.ones((40, 3)))
    alpha = lam[:, :, 1] - lam[:, :, 0]
    assert alpha.min() >= -1 and alpha.max() <= 1 and len(np.unique(alpha[:, 0])) == 8


# -- hypothesis: properties on random systems ----------------------------------------------------
SMALL = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SMALL
@given(seed=st.integers(0, 10_000), n_agents=st.integers(2, 5))
def test_dkf_without_couplings_is_the_kalman_predictor(seed: int, n_agents: int) -> None:
    """Couplings zeroed: every agent's DKF is the standard predictor of its own model, step for step.

    Tolerance 1e-10 absolute on O(1) quantities: the same float64 recursion plus exact zeros
    (the neighbours' terms multiply A_ij = 0), so only round-off of a few operations differs.
    """
    s = random_system(seed, n_agents, coupling=0.0)
    d = discretise(s, TS)
    rng = np.random.default_rng(seed)
    for i, a in enumerate(s.agents):
        m = d.nominal[i]
        Qw, Rv = 1e-3 * np.eye(a.n_x), 1e-3 * np.eye(a.n_y)
        nbrs = [s.agents[j] for j in m.neighbours]
        f = DistributedKalmanFilter(
            m,
            Qw,
            Rv,
            tuple(1e-3 * np.eye(b.n_y) for b in nbrs),
            a.x0,
            np.eye(a.n_x),
            C_neighbours=tuple(b.C for b in nbrs),
        )
        kp = KalmanPredictor(m.A, m.B, m.C, Qw, Rv, a.x0, np.eye(a.n_x))
        for _ in range(10):
            y, u = rng.normal(size=a.n_y), rng.normal(size=a.n_u)
            nb = tuple(NeighbourEstimate(rng.normal(size=b.n_x), rng.normal(size=b.n_y), np.eye(b.n_x)) for b in nbrs)
            f.update(y, u, nb)
            kp.update(y, u)
        np.testing.assert_allclose(f.x_prior, kp.x_prior, rtol=0, atol=1e-10)
        np.testing.assert_allclose(f.sigma, kp.sigma, rtol=0, atol=1e-10)


@SMALL
@given(seed=st.integers(0, 10_000), n_agents=st.integers(2, 4))
def test_agent_lmi_certificates_check_by_eigenvalues(seed: int, n_agents: int) -> None:
    """Eq. 20 on each agent of a random system: when the solver says certified, every block's smallest
    eigenvalue, rebuilt here from the returned values with numpy, is >= -1e-7 relative to the block's
    size (the solver imposes >= 1e-7 I on order-one normalised data; 1e-7 is the acceptance tolerance)."""
    s = random_system(seed, n_agents)
    d = discretise(s, TS)
    solved = 0
    for i, a in enumerate(s.agents):
        lmi = AgentLMI(d.vertices[i], a.M, a.R, a.u_max)
        x = a.x0 if np.linalg.norm(a.x0) > 1e-3 else np.full(a.n_x, 0.1)
        p = d.nominal[i].D.shape[1]
        beta = max(0.01 * float(x @ x), 1e-3) if p else 1e-6
        sol = lmi.solve(x, 0.15, beta)
        if not sol.ok:
            continue
        solved += 1
        sc = float(np.linalg.norm(x))
        blocks = lmi_blocks(
            d.vertices[i],
            lmi.M_half,
            lmi.R_half,
            sol.Q / sc**2,
            sol.Y / sc**2,
            sol.K,
            sol.gamma / sc**2,
            x / sc,
            sol.alpha * sc**2,
            sol.alpha * sol.beta,
            sol.beta / sc**2,
            (a.u_max / sc) ** 2,
        )
        for b in blocks:
            assert np.linalg.eigvalsh(0.5 * (b + b.T)).min() >= -1e-7 * max(1.0, np.abs(b).max())
    assert solved >= 1 or n_agents == 0  # the random systems are built to be stabilisable


def _kbm_reference(vertices, M, R, u_max, x):
    """KBM (1996) Theorem 1 and the input constraint (their eq. 29), transcribed independently with cvxpy,
    unnormalised: min gamma s.t. [[1, x'], [x, Q]] >= 0, for every vertex
    [[Q, (A Q + B Y)', Q M^.5, Y' R^.5], [A Q + B Y, Q, 0, 0], [M^.5 Q, 0, gamma I, 0], [R^.5 Y, 0, 0, gamma I]] >= 0,
    and [[X, Y], [Y', Q]] >= 0 with X_hh <= u_max_h^2."""
    import cvxpy as cp
    from scipy.linalg import sqrtm

    n, m = vertices[0][1].shape
    Mh, Rh = np.real(sqrtm(M)), np.real(sqrtm(R))
    g = cp.Variable()
    Q = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    X = cp.Variable((m, m), symmetric=True)
    xc = x.reshape(n, 1)
    cons = [cp.bmat([[np.ones((1, 1)), xc.T], [xc, Q]]) >> 0]
    for A, B in vertices:
        AQ = A @ Q + B @ Y
        cons.append(
            cp.bmat(
                [
                    [Q, AQ.T, Q @ Mh, Y.T @ Rh],
                    [AQ, Q, np.zeros((n, n)), np.zeros((n, m))],
                    [Mh @ Q, np.zeros((n, n)), g * np.eye(n), np.zeros((n, m))],
                    [Rh @ Y, np.zeros((m, n)), np.zeros((m, n)), g * np.eye(m)],
                ]
            )
            >> 0
        )
    cons += [cp.bmat([[X, Y], [Y.T, Q]]) >> 0, cp.diag(X) <= u_max**2]
    cp.Problem(cp.Minimize(g), cons).solve(solver=cp.CLARABEL)
    return float(g.value)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000))
def test_cmpc_on_one_agent_is_kbm(seed: int) -> None:
    """N = 1: C-MPC's gamma equals the independent KBM transcription's.

    Relative tolerance 1e-4: both are Clarabel solves of the same convex problem to its default
    accuracy (gap 1e-8 relative), but C-MPC imposes each block >= 1e-7 I on data normalised by
    ||x|| while the transcription imposes >= 0 unnormalised; the two optima differ by that margin.
    """
    s = random_system(seed, 1, max_nx=3, max_L=3)
    d = discretise(s, TS)
    a = s.agents[0]
    x = a.x0 if np.linalg.norm(a.x0) > 1e-2 else np.full(a.n_x, 0.2)
    c = CentralizedMPC(d, CMPCParams())
    dec = c.step(0, x)
    if dec.certificate.status != "optimal":
        pytest.skip("KBM infeasible for this draw (the transcription would be too)")
    ref = _kbm_reference(d.whole_vertices(), a.M, a.R, a.u_max, x)
    assert dec.certificate.gamma == pytest.approx(ref, rel=1e-4)


def test_cmpc_refuses_past_max_vertices_with_the_count() -> None:
    s = ChainSpec(n_links=9).system()
    with pytest.raises(
        ConfigError,
        match=r"^c_mpc\.max_vertices: the whole system has 512 vertices .* about "
        r"[0-9.e+]+ s",
    ):
        CentralizedMPC(discretise(s, TS), CMPCParams())


# -- every method on a system unlike the chain ----------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("method", ["rd-lmpc", "d-mpc", "c-mpc"])
def test_methods_on_a_random_heterogeneous_system(method: str) -> None:
    """A 3-agent system with different n_x, n_u and L: each method keeps every input within its bound and
    ends nearer the origin than it started (the random systems are open-loop marginal at best)."""
    s = random_system(7, 3, max_nx=3, max_nu=2, max_L=2, coupling=0.03)
    tr = simulate(
        Scenario(system=s, Ts=TS, duration=3.0, uncertainty=UncertaintySpec(kind="random", hold=5)),
        method,
        MethodParams(rd_lmpc=RDLMPCParams(horizon=10)),
    )
    assert np.all(np.abs(tr.u) <= s.u_max_vector() + 1e-12)
    assert np.linalg.norm(tr.x[-1]) < np.linalg.norm(tr.x[0])
    assert tr.t.shape == (tr.x.shape[0],) and tr.t[-1] == pytest.approx(3.0)
    for row in tr.certificates:
        for c in row:
            if c is not None:
                assert c.status in ("optimal", "reused", "fallback")


def test_one_stage_cost_with_each_agents_weights() -> None:
    """``System.stage_costs`` is :func:`stage_cost` per agent with that agent's ``M_i``, ``R_i``: compared with
    the plain ``x' M x + u' R u`` to 1e-12 relative (a few roundings of sums of ~10 products)."""
    from rdlmpc.plant.system import stage_cost

    sys_ = ChainSpec(M=3.0, R=0.5).system()
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(5, sys_.n_states)), rng.normal(size=(5, sys_.n_inputs))
    got = sys_.stage_costs(x, u)
    for i, (a, sx, su) in enumerate(zip(sys_.agents, sys_.state_slices, sys_.input_slices)):
        plain = [x[k, sx] @ a.M @ x[k, sx] + u[k, su] @ a.R @ u[k, su] for k in range(5)]
        np.testing.assert_allclose(got[:, i], plain, rtol=1e-12)
        np.testing.assert_array_equal(got[:, i], stage_cost(x[:, sx], u[:, su], a.M, a.R))
    assert sys_.stage_cost(x[0], u[0]) == float(got[0].sum())
