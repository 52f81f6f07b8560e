"""Tests of the platoon, grid and ring generators (plant/cases.py) and their presets (no network).

Every default preset is checked for: dimensions, vertex counts and graph; controllability (so
stabilisability) of every agent's nominal discretised model and of the whole system at the
polytope's centre at Ts = 0.1 s; real coupling; exactness of the polytope; validation messages
naming the field; the file round trip; and the realism of the default weights (a centralised
LQR keeps the inputs well inside u_max).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from importlib.resources import files

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from rdlmpc.plant.cases import GridSpec, PlatoonSpec, RingSpec, squarest
from rdlmpc.plant.discrete import discretise, zoh
from rdlmpc.plant.system import System
from rdlmpc.plant.validate import ConfigError

TS = 0.1
SPECS = {"platoon": PlatoonSpec, "grid": GridSpec, "ring": RingSpec}
CASES = list(SPECS)
#: (agents, n_x, n_u, n_y, vertices per agent) of the default presets.
DIMS = {"platoon": (4, 3, 1, 2, 2), "grid": (9, 4, 2, 2, 2), "ring": (4, 4, 2, 2, 4)}

#: PBH threshold: sigma_min([A - lam I, B]) / ||[A B]||_2 must exceed this at every eigenvalue.
#: The integrator modes make A defective (eigenvalue 1 in a Jordan block), whose computed
#: eigenvalues are off by ~sqrt(eps) ~ 1.5e-8, so sigma_min is off by up to ~1e-8 relative;
#: 1e-6 is 100 times above that. The defaults' smallest margin is 1.5e-3 (the ring's whole system).
PBH_TOL = 1e-6
#: A stabilising LQR puts every closed-loop eigenvalue strictly inside the unit circle; 1e-3 is
#: far above eigenvalue round-off (1e-8, as above) and below the defaults' margin (>= 0.018).
RHO_MARGIN = 1e-3


def preset_path(name: str) -> str:
    return str(files("rdlmpc.protocol").joinpath("presets", f"{name}.toml"))


def pbh_margin(A: np.ndarray, B: np.ndarray) -> float:
    """Smallest ``sigma_min([A - lam I, B]) / ||[A B]||`` over *all* eigenvalues (controllability)."""
    n = A.shape[0]
    scale = np.linalg.norm(np.hstack([A, B]), 2)
    return min(
        np.linalg.svd(np.hstack([A - lam * np.eye(n), B]), compute_uv=False)[-1] / scale for lam in np.linalg.eigvals(A)
    )


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    P = solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def assert_stabilisable(A: np.ndarray, B: np.ndarray) -> None:
    """PBH rank at every eigenvalue (controllable, hence stabilisable) and a stabilising discrete LQR."""
    assert pbh_margin(A, B) > PBH_TOL
    K = lqr(A, B, np.eye(A.shape[0]), np.eye(B.shape[1]))
    assert max(abs(np.linalg.eigvals(A - B @ K))) < 1.0 - RHO_MARGIN


# -- (d) dimensions, vertices, graph -----------------------------------------------------------------
@pytest.mark.parametrize("case", CASES)
def test_default_dimensions_and_vertices(case: str) -> None:
    sys_ = SPECS[case]().system()
    N, nx, nu, ny, L = DIMS[case]
    assert sys_.time == "continuous" and sys_.name == case
    assert sys_.n_agents == N
    for a in sys_.agents:
        assert (a.n_x, a.n_u, a.n_y, a.n_vertices) == (nx, nu, ny, L)
        assert len(a.state_names) == nx and len(a.input_names) == nu
        assert np.all(np.linalg.eigvalsh(a.M) >= 0) and np.all(np.linalg.eigvalsh(a.R) > 0)
    assert sys_.n_whole_vertices == L**N
    # per-vertex couplings where A_ij depends on the receiving agent's mass
    for c in sys_.couplings:
        if case == "platoon":
            assert len(c.A) == 1
        else:
            assert len(c.A) == L
            assert not np.array_equal(c.A[0], c.A[-1])  # 1/m differs between the extreme vertices


def test_platoon_graph_is_directed_predecessor_follower() -> None:
    sys_ = PlatoonSpec().system()
    assert [a.name for a in sys_.agents] == ["v0", "v1", "v2", "v3"]
    assert sys_.neighbours(0) == ()
    for i in range(1, sys_.n_agents):
        assert sys_.neighbours(i) == (i - 1,)
        assert np.all(sys_.coupling(i - 1, i) == 0.0)  # the leader does not hear its follower
        assert sys_.coupling(i, i - 1)[0, 1] == 1.0  # gap error grows with the predecessor's speed


def test_grid_graph_is_the_4_neighbour_lattice() -> None:
    spec = GridSpec()
    sys_ = spec.system()
    assert [a.name for a in sys_.agents] == [f"r{r}_{c}" for r in range(3) for c in range(3)]
    for k in range(sys_.n_agents):
        r, c = divmod(k, 3)
        want = tuple(sorted(j for j in range(9) if abs(j // 3 - r) + abs(j % 3 - c) == 1))
        assert sys_.neighbours(k) == want
        assert len(want) <= 4
    assert sorted(len(sys_.neighbours(k)) for k in range(9)) == [2, 2, 2, 2, 3, 3, 3, 3, 4]
    # symmetric graph; the Laplacian diagonal -k deg / m sits in A_ii
    for k in range(9):
        for j in sys_.neighbours(k):
            assert k in sys_.neighbours(j)
        for l, m in enumerate(spec.vertex_masses(k)):
            deg = len(sys_.neighbours(k))
            assert sys_.agents[k].A[l][2, 0] == pytest.approx(-spec.stiffness * deg / m, rel=1e-15)
            for j in sys_.neighbours(k):
                assert sys_.coupling(k, j, l)[2, 0] == pytest.approx(spec.stiffness / m, rel=1e-15)


@pytest.mark.parametrize("n", [3, 4, 7])
def test_ring_graph_is_cyclic_degree_2(n: int) -> None:
    sys_ = RingSpec(n=n).system()
    for k in range(n):
        assert sys_.neighbours(k) == tuple(sorted({(k - 1) % n, (k + 1) % n}))
        assert len(sys_.neighbours(k)) == 2


def test_ring_actuation_and_coupling_are_not_diagonal() -> None:
    """B's force block R(psi) G / m and the chord-wise boom block k e e' / m have non-zero off-diagonals.

    Threshold 1e-3: for the default n = 4 (headings 90, 180, 270, 360 deg) every entry of
    R(psi) G / m is at least sin(30 deg) / 36 kg ~ 0.014, and every off-diagonal of k e e' / m is
    k / (2 m) >= 0.28 (chords at 45 deg); round-off is ~1e-16.
    """
    sys_ = RingSpec().system()
    for i, a in enumerate(sys_.agents):
        for l in range(a.n_vertices):
            F = a.B[l][2:4, :]
            assert np.all(np.abs(F) > 1e-3), F
            for j in sys_.neighbours(i):
                K = sys_.coupling(i, j, l)[2:4, 0:2]
                assert abs(K[0, 1]) > 1e-3 and abs(K[1, 0]) > 1e-3
        # four distinct vertices (mass x drag)
        assert len({tuple(np.round(A.ravel(), 12)) for A in a.A}) == 4


# -- (a), (b) stabilisability --------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES)
def test_every_agent_nominal_and_vertex_model_is_stabilisable(case: str) -> None:
    d = discretise(SPECS[case]().system(), TS)
    for i, m in enumerate(d.nominal):
        assert_stabilisable(m.A, m.B)
        for v in d.vertices[i]:
            assert_stabilisable(v.A, v.B)


@pytest.mark.parametrize("case", CASES)
def test_whole_system_at_the_centre_is_stabilisable(case: str) -> None:
    assert_stabilisable(*discretise(SPECS[case]().system(), TS).whole_nominal())


# -- (c) the coupling is real -------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES)
def test_whole_system_is_not_block_diagonal(case: str) -> None:
    """Off-diagonal blocks of sys.whole() are non-zero exactly on the graph's edges.

    Threshold 1e-3 on the largest entry of each edge's block: at the centre that is 1 (platoon),
    k/m ~ 0.5 (grid) and k/(2m) ~ 0.3 (ring, a chord at 45 deg), all far above it; non-edges are
    exact zeros (nothing is written there).
    """
    sys_ = SPECS[case]().system()
    A, _ = sys_.whole()
    s = sys_.state_slices
    for i in range(sys_.n_agents):
        for j in range(sys_.n_agents):
            if i == j:
                continue
            block = A[s[i], s[j]]
            if j in sys_.neighbours(i):
                assert np.abs(block).max() > 1e-3
            else:
                assert np.all(block == 0.0)


@pytest.mark.parametrize("case", ["grid", "ring"])
def test_coupling_changes_the_spectrum(case: str) -> None:
    """Undirected spring couplings move the eigenvalues away from the block-diagonal part's.

    Compared after sorting; a difference > 1e-2 against eigenvalue round-off of ~1e-8
    (defective integrator modes, as for PBH_TOL).
    """
    sys_ = SPECS[case]().system()
    A, _ = sys_.whole()
    Ad = np.zeros_like(A)
    for s in sys_.state_slices:
        Ad[s, s] = A[s, s]
    ev = np.sort_complex(np.linalg.eigvals(A))
    ev_d = np.sort_complex(np.linalg.eigvals(Ad))
    assert np.abs(ev - ev_d).max() > 1e-2


def test_platoon_disturbance_travels_down_the_string() -> None:
    """Only the leader starts off (2 m/s too fast): one sample later the first follower's gap has grown.

    Open loop, exact whole ZOH: e_1(Ts) = integral of dv_0 ~ 2 m/s * 0.1 s = 0.2 m; > 0.1 m
    leaves room for the drag's slow-down (c/m Ts ~ 2e-3). The second follower is untouched in
    one sample beyond a 3rd-order-in-Ts term (checked < 1e-2 m, it is O(Ts^2 c/m) ~ 1e-5).
    """
    sys_ = PlatoonSpec().system()
    Phi, _ = zoh(*sys_.whole(), TS)
    x = np.zeros(sys_.n_states)
    x[1] = 2.0
    x1 = Phi @ x
    assert x1[3] > 0.1
    assert abs(x1[6]) < 1e-2


# -- the polytope is exact in continuous time ------------------------------------------------------------
def _stack(A, B, Ds) -> np.ndarray:
    return np.hstack([A, B] + list(Ds))


@pytest.mark.parametrize("seed", [0, 1])
def test_platoon_polytope_covers_the_lag_interval_exactly(seed: int) -> None:
    """At any lag in [lag_min, lag_max] the matrices are the convex combination with weights affine in 1/tau.

    Exact up to round-off: 1e-12 absolute on O(1..5) entries.
    """
    spec = PlatoonSpec()
    sys_ = spec.system()
    rng = np.random.default_rng(seed)
    for i in range(sys_.n_agents):
        for tau in rng.uniform(spec.lag_min, spec.lag_max, 5):
            w = (1 / tau - 1 / spec.lag_min) / (1 / spec.lag_max - 1 / spec.lag_min)
            lam = np.array([1 - w, w])
            assert 0 <= w <= 1
            A, B, D = sys_.agent_matrices(i, lam)
            want = _stack(spec.A_ii(i, tau), spec.B_i(i, tau), [spec.A_ij(i, j) for j in sys_.neighbours(i)])
            np.testing.assert_allclose(np.hstack([A, B, D]), want, rtol=0, atol=1e-12)


def test_grid_polytope_covers_the_mass_interval_exactly() -> None:
    """Weights affine in 1/m reproduce A_ii, B_i and every A_ij at any mass in the interval (1e-12, round-off)."""
    spec = GridSpec()
    sys_ = spec.system()
    rng = np.random.default_rng(2)
    for k in range(sys_.n_agents):
        m0, m1 = spec.vertex_masses(k)
        for m in rng.uniform(m0, m1, 4):
            w = (1 / m - 1 / m0) / (1 / m1 - 1 / m0)
            A, B, D = sys_.agent_matrices(k, np.array([1 - w, w]))
            want = _stack(spec.A_ii(k, m), spec.B_i(k, m), [spec.A_ij(k, j, m) for j in sys_.neighbours(k)])
            np.testing.assert_allclose(np.hstack([A, B, D]), want, rtol=0, atol=1e-12)


def test_ring_polytope_covers_the_mass_drag_box_exactly() -> None:
    """The 4 vertices with product weights (affine in 1/m) x (affine in s) give the matrices at any (m, s).

    The matrices are affine in (1/m, s/m); with weights t_a u_b the combination is
    f(sum t_a/m_a, (sum t_a/m_a)(sum u_b s_b)) = f(1/m, s/m). 1e-12 absolute: round-off on O(1) entries.
    """
    spec = RingSpec()
    sys_ = spec.system()
    rng = np.random.default_rng(3)
    for k in range(sys_.n_agents):
        (m0, s0), _, (m1, _), (_, s1) = spec.vertex_params(k)
        for m, s in zip(rng.uniform(m0, m1, 4), rng.uniform(s0, s1, 4)):
            t = (1 / m - 1 / m0) / (1 / m1 - 1 / m0)
            u = (s - s0) / (s1 - s0)
            lam = np.array([(1 - t) * (1 - u), (1 - t) * u, t * (1 - u), t * u])
            A, B, D = sys_.agent_matrices(k, lam)
            want = _stack(spec.A_ii(k, m, s), spec.B_i(k, m), [spec.A_ij(k, j, m) for j in sys_.neighbours(k)])
            np.testing.assert_allclose(np.hstack([A, B, D]), want, rtol=0, atol=1e-12)


# -- realism of the defaults ----------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES)
def test_default_weights_keep_inputs_well_inside_u_max(case: str) -> None:
    """A centralised LQR with the agents' (M, R), designed at the centre, run from x0 on the exact ZOH.

    At the centre and at the two extreme whole vertices (every agent at its first / last vertex):
    peak |u_h| / u_max_h <= 0.6 (the defaults are tuned to about 0.5 or less at the centre: 0.53,
    0.23, 0.32) and ||x|| below 5 % of ||x0|| within the preset's duration (settling at the
    slowest vertex: 14 s, 7 s, 10 s).
    """
    with open(preset_path(case), "rb") as f:
        duration = tomllib.load(f)["run"]["duration"]
    sys_ = SPECS[case]().system()
    Q, R = sys_.weights()
    K = lqr(*discretise(sys_, TS).whole_nominal(), Q, R)
    u_max = sys_.u_max_vector()
    last = tuple(a.n_vertices - 1 for a in sys_.agents)
    for vertex in (None, (0,) * sys_.n_agents, last):
        Phi, Gam = zoh(*sys_.whole(vertex=vertex), TS)
        x = sys_.x0_vector()
        n0 = np.linalg.norm(x)
        peak = 0.0
        for _ in range(round(duration / TS)):
            u = -K @ x
            peak = max(peak, float(np.max(np.abs(u) / u_max)))
            x = Phi @ x + Gam @ u
        assert peak <= 0.6
        assert np.linalg.norm(x) < 0.05 * n0


# -- (e) validation ---------------------------------------------------------------------------------------
BAD = [
    (PlatoonSpec, {"n_vehicles": 1}, "platoon.n_vehicles"),
    (PlatoonSpec, {"n_vehicles": 2.0}, "platoon.n_vehicles"),
    (PlatoonSpec, {"n_vehicles": True}, "platoon.n_vehicles"),
    (PlatoonSpec, {"mass": -1.0}, "platoon.mass"),
    (PlatoonSpec, {"mass": [1.0, 0.0]}, "platoon.mass"),
    (PlatoonSpec, {"mass": []}, "platoon.mass"),
    (PlatoonSpec, {"mass": [1.0, float("nan")]}, r"platoon.mass\[1\]"),
    (PlatoonSpec, {"drag": -0.1}, "platoon.drag"),
    (PlatoonSpec, {"lag_min": 0.0}, "platoon.lag_min"),
    (PlatoonSpec, {"lag_min": 0.6, "lag_max": 0.5}, "platoon.lag_max"),
    (PlatoonSpec, {"u_max": 0.0}, "platoon.u_max"),
    (PlatoonSpec, {"x0": [0.0, 1.0]}, "platoon.x0"),
    (PlatoonSpec, {"M": [1.0, -1.0, 0.0]}, "platoon.M"),
    (PlatoonSpec, {"M": [1.0, 1.0]}, "platoon.M"),
    (PlatoonSpec, {"R": 0.0}, "platoon.R"),
    (GridSpec, {"rows": 0}, "grid.rows"),
    (GridSpec, {"cols": -2}, "grid.cols"),
    (GridSpec, {"rows": 1, "cols": 1}, "grid.cols"),
    (GridSpec, {"rows": "3"}, "grid.rows"),
    (GridSpec, {"mass": -2.0}, "grid.mass"),
    (GridSpec, {"mass_uncertainty": 1.0}, "grid.mass_uncertainty"),
    (GridSpec, {"mass_uncertainty": -0.1}, "grid.mass_uncertainty"),
    (GridSpec, {"stiffness": 0.0}, "grid.stiffness"),
    (GridSpec, {"damping": -1.0}, "grid.damping"),
    (GridSpec, {"friction": float("inf")}, "grid.friction"),
    (GridSpec, {"u_max": -1.0}, "grid.u_max"),
    (GridSpec, {"displacement": -0.1}, "grid.displacement"),
    (GridSpec, {"M": 0.0}, "grid.M"),
    (GridSpec, {"R": -1.0}, "grid.R"),
    (RingSpec, {"n": 2}, "ring.n"),
    (RingSpec, {"mass": [30.0, -1.0]}, "ring.mass"),
    (RingSpec, {"mass_uncertainty": 1.5}, "ring.mass_uncertainty"),
    (RingSpec, {"drag": [10.0]}, "ring.drag"),
    (RingSpec, {"drag": [10.0, 0.0]}, r"ring.drag\[1\]"),
    (RingSpec, {"drag_uncertainty": 1.0}, "ring.drag_uncertainty"),
    (RingSpec, {"stiffness": -20.0}, "ring.stiffness"),
    (RingSpec, {"thruster_angle": 0.0}, "ring.thruster_angle"),
    (RingSpec, {"thruster_angle": 90.0}, "ring.thruster_angle"),
    (RingSpec, {"u_max": 0.0}, "ring.u_max"),
    (RingSpec, {"R": 0.0}, "ring.R"),
]


@pytest.mark.parametrize("cls, kwargs, field", BAD, ids=[f"{c.__name__}-{'-'.join(k)}" for c, k, _ in BAD])
def test_validation_names_the_field(cls, kwargs, field) -> None:
    with pytest.raises(ConfigError, match=field):
        cls(**kwargs)


# -- (f) round trips -------------------------------------------------------------------------------------
def assert_same_system(a: System, b: System) -> None:
    assert (a.time, a.name, a.n_agents) == (b.time, b.name, b.n_agents)
    for x, y in zip(a.agents, b.agents):
        assert x.name == y.name
        assert x.state_names == y.state_names and x.input_names == y.input_names
        assert len(x.A) == len(y.A) and len(x.B) == len(y.B)
        for p, q in zip(x.A + x.B, y.A + y.B):
            assert np.array_equal(p, q)
        for key in ("C", "M", "R", "u_max", "x0"):
            assert np.array_equal(getattr(x, key), getattr(y, key)), key
        for key in ("S", "process_noise", "measurement_noise", "uncertainty"):
            assert (getattr(x, key) is None) == (getattr(y, key) is None), key
    assert [(c.src, c.dst) for c in a.couplings] == [(c.src, c.dst) for c in b.couplings]
    for c, d in zip(a.couplings, b.couplings):
        assert len(c.A) == len(d.A)
        for p, q in zip(c.A, d.A):
            assert np.array_equal(p, q)


@pytest.mark.parametrize("case", CASES)
def test_file_form_round_trips_exactly(case: str) -> None:
    """to_dict -> from_dict, and through JSON text (repr of a float round-trips exactly): equal bit for bit."""
    sys_ = SPECS[case]().system()
    assert_same_system(sys_, System.from_dict(sys_.to_dict()))
    assert_same_system(sys_, System.from_dict(json.loads(json.dumps(sys_.to_dict()))))


@pytest.mark.parametrize("case", CASES)
def test_config_table_round_trips(case: str) -> None:
    spec = SPECS[case]()
    assert SPECS[case](**spec.as_config()) == spec
    assert SPECS[case](**json.loads(json.dumps(spec.as_config()))) == spec


# -- scaling ----------------------------------------------------------------------------------------------
def test_platoon_with_count_cycles_the_mass_pattern() -> None:
    spec = PlatoonSpec().with_count(7)
    assert spec.n_vehicles == 7 and spec.system().n_agents == 7
    assert spec.masses() == (1.0, 1.2, 0.9, 1.1, 1.0, 1.2, 0.9)
    assert PlatoonSpec(mass=1.5).with_count(3).masses() == (1.5, 1.5, 1.5)
    assert PlatoonSpec().with_count(2).masses() == (1.0, 1.2)
    assert PlatoonSpec().with_count(3).with_count(4) == PlatoonSpec()
    with pytest.raises(ConfigError, match="platoon.n_vehicles"):
        PlatoonSpec().with_count(1)


@pytest.mark.parametrize(
    "n, rows, cols", [(2, 1, 2), (7, 1, 7), (9, 3, 3), (12, 3, 4), (16, 4, 4), (18, 3, 6), (32, 4, 8), (36, 6, 6)]
)
def test_grid_with_count_is_the_most_square_factorisation(n: int, rows: int, cols: int) -> None:
    assert squarest(n) == (rows, cols)
    spec = GridSpec().with_count(n)
    assert (spec.rows, spec.cols) == (rows, cols)
    assert spec.system().n_agents == n


def test_grid_with_count_rejects_a_lone_robot() -> None:
    with pytest.raises(ConfigError, match="grid"):
        GridSpec().with_count(1)
    with pytest.raises(ConfigError, match="grid"):
        GridSpec().with_count(0)


def test_ring_with_count() -> None:
    assert RingSpec().with_count(8).system().n_agents == 8
    with pytest.raises(ConfigError, match="ring.n"):
        RingSpec().with_count(2)


@pytest.mark.parametrize("case, n", [("platoon", 16), ("grid", 16), ("ring", 16)])
def test_scaled_cases_stay_stabilisable(case: str, n: int) -> None:
    d = discretise(SPECS[case]().with_count(n).system(), TS)
    for m in d.nominal:
        assert_stabilisable(m.A, m.B)
    assert_stabilisable(*d.whole_nominal())


# -- presets ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES)
def test_preset_spells_out_the_defaults(case: str) -> None:
    with open(preset_path(case), "rb") as f:
        data = tomllib.load(f)
    run = data["run"]
    assert run["method"] == "rd-lmpc" and run["Ts"] == TS and run["seed"] == 0 and run["mode"] == "lockstep"
    assert 0 < run["duration"] <= 20.0
    assert SPECS[case](**data[case]) == SPECS[case]()
    assert set(data[case]) == set(SPECS[case]().as_config())
    assert data["uncertainty"] == {"kind": "random", "hold": 20}
    # the fast settings, and nothing of their own: the default kappa rule needs no per-preset alpha_search
    assert data["rd_lmpc"] == {"lmi_reuse": True, "lmi_headroom": 1.1}


def test_kbm_preset_parses_as_the_benchmark() -> None:
    """Kothare, Balakrishnan & Morari (1996), Example 1: the two vertices alpha = 0.1 and 10 (exact values)."""
    path = preset_path("kbm")
    sys_ = System.from_toml(path)
    assert sys_.time == "discrete" and sys_.n_agents == 1 and sys_.couplings == ()
    a = sys_.agents[0]
    kappa = 0.787
    for A, alpha in zip(a.A, (0.1, 10.0)):
        np.testing.assert_allclose(A, [[1.0, 0.1], [0.0, 1.0 - 0.1 * alpha]], rtol=0, atol=1e-15)
    for B in a.B:
        np.testing.assert_allclose(B, [[0.0], [0.1 * kappa]], rtol=0, atol=1e-15)
    assert np.array_equal(a.C, [[1.0, 0.0]])
    assert a.u_max.tolist() == [2.0] and a.x0.tolist() == [0.05, 0.0]
    with open(path, "rb") as f:
        run = tomllib.load(f)["run"]
    assert run["method"] == "c-mpc" and run["Ts"] == TS
    for A in a.A:
        assert_stabilisable(A, a.B[0])
    assert_same_system(sys_, System.from_dict(sys_.to_dict()))


@pytest.mark.parametrize("case", CASES)
def test_generators_are_frozen(case: str) -> None:
    """A generator cannot be changed in place: copies come from with_count (or dataclasses.replace)."""
    spec = SPECS[case]()
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.R = 1.0  # type: ignore[misc]


def test_ring_thrusters_are_unit_forces() -> None:
    """Each column of R(psi) G is a unit force direction (1e-15: cos^2 + sin^2 in float64)."""
    spec = RingSpec()
    for k in range(spec.n):
        np.testing.assert_allclose(np.linalg.norm(spec.allocation(k), axis=0), 1.0, rtol=0, atol=1e-15)
