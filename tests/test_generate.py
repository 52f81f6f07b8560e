"""The random system generator (plant/generate.py): valid, reproducible, physical, uncertain where drawn,
stabilisable and detectable at every vertex, and a file that reads back to the same system."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rdlmpc.plant.discrete import discretise, zoh
from rdlmpc.plant.generate import GRAPHS, MAX_ATTEMPTS, UNCERTAIN, RandomSpec, draw, random_system
from rdlmpc.plant.system import System, system_from_tables
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol import configref
from rdlmpc.protocol.config import RunConfig, RunSection, loads

#: Few examples, no deadline: a draw with 4 agents and 4 vertices each takes tens of ms on a loaded machine.
FEW = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SEEDS = st.integers(0, 2**32 - 1)
TS = RandomSpec().Ts
#: PBH: ``sigma_min([A - lambda I, B]) / max(1, ||[A, B]||)`` must exceed this at every eigenvalue with
#: ``|lambda| >= 1 - UNIT_TOL``. A rank deficiency shows as round-off, ~1e-15 relative on these O(1..100)
#: matrices (eigenvalues of a non-defective matrix are accurate to ~1e-13 relative); the draws' generic margins
#: are orders of magnitude above (docs/cases.md, test_pbh_margins_are_far_from_round_off); 1e-9 separates the two.
PBH_TOL = 1e-9
#: Eigenvalues within this of the unit circle count as not asymptotically stable (rigid-body modes sit at
#: exactly 1 up to round-off, ~1e-15).
UNIT_TOL = 1e-9


def _pbh_margin(A: np.ndarray, B: np.ndarray) -> float:
    """Smallest relative ``sigma_min([A - lambda I, B])`` over the eigenvalues ``|lambda| >= 1 - UNIT_TOL``
    (inf if A is stable): > PBH_TOL means stabilisable. Detectability is this of ``(A', C')``."""
    lam = np.linalg.eigvals(A)
    scale = max(1.0, float(np.linalg.norm(np.hstack([A, B]), 2)))
    out = np.inf
    for z in lam[np.abs(lam) >= 1.0 - UNIT_TOL]:
        M = np.hstack([A - z * np.eye(len(A)), B.astype(complex)])
        out = min(out, float(np.linalg.svd(M, compute_uv=False)[-1]) / scale)
    return out


def _pbh_failure(system: System) -> str | None:
    """Why some agent is not stabilisable or not detectable at some vertex (its own model at TS), or None."""
    d = discretise(system, TS)
    for i, verts in enumerate(d.vertices):
        for l, v in enumerate(verts):
            if _pbh_margin(v.A, v.B) <= PBH_TOL:
                return f"agent {i} vertex {l}: not stabilisable"
            if _pbh_margin(v.A.T, v.C.T) <= PBH_TOL:
                return f"agent {i} vertex {l}: not detectable"
    return None


# -- valid, consistent, reproducible ----------------------------------------------------------------
@FEW
@given(seed=SEEDS)
def test_every_draw_is_a_valid_system_with_consistent_shapes(seed: int) -> None:
    """The project's own validation accepts it twice: the System's file form read back, and a run config on it."""
    d = draw(seed)
    s = d.system
    assert system_from_tables(s.to_dict()) == s
    RunConfig(run=RunSection(Ts=TS), system=s, chain=None)  # raises ConfigError if anything is wrong
    spec = RandomSpec()
    assert spec.agents[0] <= s.n_agents <= spec.agents[1]
    for i, a in enumerate(s.agents):
        n, m = a.n_x, a.n_u
        assert 2 <= n <= 2 * spec.dof[1] + spec.inputs[1] and n % 1 == 0
        assert 1 <= m <= spec.inputs[1] and spec.vertices[0] <= a.n_vertices <= spec.vertices[1]
        assert len(d.uncertain[i]) >= 1 and a.n_vertices <= 2 ** len(d.uncertain[i])
        assert all(A.shape == (n, n) for A in a.A) and all(B.shape == (n, m) for B in a.B)
        assert a.C.shape[1] == n and a.M.shape == (n, n) and a.R.shape == (m, m)
        assert np.all(a.u_max > 0) and np.all(np.isfinite(a.u_max)) and np.linalg.norm(a.x0) > 0
        for j in s.neighbours(i):
            for l in range(a.n_vertices):
                assert s.coupling(i, j, l).shape == (n, s.agents[j].n_x)


@FEW
@given(seed=SEEDS)
def test_one_seed_one_system(seed: int) -> None:
    """Bit for bit the same system from the same seed (System equality compares every matrix exactly)."""
    assert random_system(seed) == random_system(seed)
    assert draw(seed).description == draw(seed).description


def test_different_seeds_give_different_systems() -> None:
    systems = [random_system(s) for s in range(10)]
    assert all(systems[i] != systems[j] for i in range(10) for j in range(i + 1, 10))


def test_a_generator_seed_is_reproducible_too() -> None:
    assert random_system(np.random.default_rng(5)) == random_system(np.random.default_rng(5))


def test_streams_are_independent_across_aspects() -> None:
    """Another sensor choice leaves the physics of the seed as it was (every A, B and coupling bit for bit)."""
    for seed in range(6):
        a, b = (random_system(seed, sensors=(k,), p_discrete=0.0) for k in ("full", "position"))
        assert a.n_agents == b.n_agents and a.couplings == b.couplings
        for x, y in zip(a.agents, b.agents):
            assert all(np.array_equal(p, q) for p, q in zip(x.A + x.B, y.A + y.B))
            assert np.array_equal(x.C, np.eye(x.n_x)) and y.n_y < y.n_x


# -- the structure drawn ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", GRAPHS)
def test_each_graph_kind_has_its_edges(kind: str) -> None:
    for seed in range(4):
        d = draw(seed, graphs=(kind,), agents=(4, 4))
        s = d.system
        edges = {(s.index[c.src], s.index[c.dst]) for c in s.couplings}
        N = s.n_agents
        expected = {
            "chain": {(i, i + 1) for i in range(N - 1)} | {(i + 1, i) for i in range(N - 1)},
            "ring": {(i, (i + 1) % N) for i in range(N)} | {((i + 1) % N, i) for i in range(N)},
            "star": {(0, i) for i in range(1, N)} | {(i, 0) for i in range(1, N)},
            "predecessor": {(i - 1, i) for i in range(1, N)},
            "directed-ring": {((i - 1) % N, i) for i in range(N)},
        }.get(kind)
        assert d.graph == kind
        if expected is not None:
            assert edges == expected
        else:  # Erdos-Renyi: undirected and connected
            assert all((j, i) in edges for i, j in edges)
            reach, todo = {0}, [0]
            while todo:
                i = todo.pop()
                for a, b in edges:
                    if a == i and b not in reach:
                        reach.add(b)
                        todo.append(b)
            assert reach == set(range(N))


def test_an_undirected_edge_is_one_spring_damper_felt_by_both() -> None:
    """The two ends of one physical spring-damper: mass a of agent 0 is pulled by mass b of agent 1 and b by a,
    with the same stiffness-to-damping ratio k / c on both sides (each divided by its own mass), to 1e-12
    relative (two divisions by the masses, then one of the ratio)."""
    for seed in range(5):
        s = random_system(
            seed, graphs=("chain",), uncertain=("gain",), p_discrete=0.0, agents=(2, 2), c_coupling=(0.1, 0.5)
        )
        d0, d1 = (_dof(a) for a in s.agents)
        A01, A10 = s.coupling(0, 1), s.coupling(1, 0)
        ((ra, cb),), ((rb, ca),) = np.argwhere(A01[:, :d1] != 0), np.argwhere(A10[:, :d0] != 0)
        assert np.count_nonzero(A01) == 2 and np.count_nonzero(A10) == 2
        assert ra - d0 == ca and rb - d1 == cb  # the same two masses at both ends
        np.testing.assert_allclose(A01[ra, cb] / A01[ra, d1 + cb], A10[rb, ca] / A10[rb, d0 + ca], rtol=1e-12)


@pytest.mark.parametrize("kind", ["position", "full", "random"])
def test_sensor_kinds(kind: str) -> None:
    for seed in range(5):
        for a in random_system(seed, sensors=(kind,)).agents:
            d = _dof(a)
            if kind == "full":
                np.testing.assert_array_equal(a.C, np.eye(a.n_x))
            elif kind == "position":
                np.testing.assert_array_equal(a.C, np.hstack([np.eye(d), np.zeros((d, a.n_x - d))]))
            else:
                assert 1 <= a.n_y <= a.n_x and np.linalg.matrix_rank(a.C) == a.n_y


def _dof(a) -> int:
    """Masses of an agent: its states less the lag states (named f1, ...), halved."""
    return (a.n_x - sum(n.startswith("f") for n in a.state_names)) // 2


def _centre(a) -> np.ndarray:
    return sum(a.A) / a.n_vertices


def test_unstable_agents_are_unstable_and_the_others_passive() -> None:
    """p_unstable = 1: every agent's own continuous A_ii has an eigenvalue in the right half-plane at the centre.
    p_unstable = 0: masses, springs and dampers are passive: no eigenvalue right of -0 + 1e-9 at any vertex
    (1e-9: rigid-body modes sit at 0 up to round-off of O(10) entries, ~1e-14)."""
    for seed in range(8):
        d = draw(seed, p_unstable=1.0, p_discrete=0.0)
        assert all(d.unstable)
        for a in d.system.agents:
            assert np.linalg.eigvals(_centre(a)).real.max() > 1e-6
        for a in random_system(seed, p_unstable=0.0, p_discrete=0.0).agents:
            assert max(np.linalg.eigvals(A).real.max() for A in a.A) <= 1e-9


@pytest.mark.parametrize("param", UNCERTAIN)
def test_the_vertices_differ_where_the_uncertainty_is_drawn(param: str) -> None:
    """One uncertain parameter: two vertices, distinct, and they differ only in the matrices it enters
    (continuous time: gain only in B, stiffness and damping only in A, coupling in A and A_ij; mass in all)."""
    seen = 0
    for seed in range(6):
        d = draw(seed, uncertain=(param,), vertices=(2, 2), p_discrete=0.0, agents=(2, 3))
        s = d.system
        for i, a in enumerate(s.agents):
            if not d.uncertain[i]:  # e.g. coupling on an agent that hears nobody: nothing to draw, one vertex
                assert a.n_vertices == 1 and (param != "coupling" or not s.neighbours(i))
                continue
            seen += 1
            assert a.n_vertices == 2
            direct = bool(np.any(a.B[0][: 2 * _dof(a)]))  # a lagged input's B is g / tau: no mass in it
            dA = not np.array_equal(a.A[0], a.A[1])
            dB = not np.array_equal(a.B[0], a.B[1])
            dC = any(not np.array_equal(s.coupling(i, j, 0), s.coupling(i, j, 1)) for j in s.neighbours(i))
            assert (dA, dB, dC) == {
                "gain": (False, True, False),
                "stiffness": (True, False, False),
                "damping": (True, False, False),
                "coupling": (True, False, True),
                "mass": (True, direct, bool(s.neighbours(i))),
            }[param]
    assert seen >= 3


@FEW
@given(seed=SEEDS)
def test_every_vertex_is_distinct(seed: int) -> None:
    s = random_system(seed)
    for i, a in enumerate(s.agents):
        stacked = [
            np.concatenate([a.A[l].ravel(), a.B[l].ravel()] + [s.coupling(i, j, l).ravel() for j in s.neighbours(i)])
            for l in range(a.n_vertices)
        ]
        for l in range(a.n_vertices):
            for k in range(l):
                assert not np.array_equal(stacked[l], stacked[k])


# -- time domains -------------------------------------------------------------------------------------
@FEW
@given(seed=SEEDS)
def test_continuous_draws_discretise_and_discrete_ones_are_their_zoh(seed: int) -> None:
    """The same seed in discrete time is, vertex by vertex, the exact ZOH at Ts of its continuous draw
    (bit for bit: the same discretise call), and discretising it again returns its own matrices."""
    ct = random_system(seed, p_discrete=0.0)
    dt = random_system(seed, p_discrete=1.0)
    assert ct.time == "continuous" and dt.time == "discrete"
    dc = discretise(ct, TS)
    for i, a in enumerate(dt.agents):
        for l, v in enumerate(dc.vertices[i]):
            assert np.all(np.isfinite(v.A)) and np.array_equal(v.A, a.A[l]) and np.array_equal(v.B, a.B[l])
            for b, j in enumerate(ct.neighbours(i)):
                np.testing.assert_array_equal(v.D_block(b), dt.coupling(i, j, l))
    dd = discretise(dt, TS)
    assert all(np.array_equal(v.A, a.A[l]) for i, a in enumerate(dt.agents) for l, v in enumerate(dd.vertices[i]))


def test_a_continuous_agent_is_its_zoh() -> None:
    """The per-agent discretisation of a continuous draw is zoh(A_ii, [B, A_ij]) (neighbours held), to 1e-12
    relative (the same expm on the same data)."""
    s = random_system(11, p_discrete=0.0)
    d = discretise(s, TS)
    a = s.agents[0]
    D = np.hstack([s.coupling(0, j, 0) for j in s.neighbours(0)] or [np.zeros((a.n_x, 0))])
    Phi, G = zoh(a.A[0], np.hstack([a.B[0], D]), TS)
    np.testing.assert_allclose(d.vertices[0][0].A, Phi, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(d.vertices[0][0].B, G[:, : a.n_u], rtol=1e-12, atol=1e-14)


# -- the file -------------------------------------------------------------------------------------------
@FEW
@given(seed=SEEDS)
def test_the_toml_file_reads_back_to_an_equal_system(seed: int) -> None:
    """configref.to_toml (what `rdlmpc generate` writes) then the config loader: the same System, bit for bit
    (floats are written with repr, which round-trips)."""
    s = random_system(seed)
    text = configref.to_toml(RunConfig(run=RunSection(Ts=TS), system=s, chain=None))
    assert loads(text).system_spec == s


# -- stabilisable and detectable ---------------------------------------------------------------------
@FEW
@given(seed=SEEDS)
def test_stabilisable_and_detectable_at_every_vertex(seed: int) -> None:
    """Each agent's own model (A_ii, B_i, C_i) at every vertex, discretised at Ts: PBH (_pbh_margin)."""
    assert _pbh_failure(random_system(seed)) is None


def test_pbh_margins_are_far_from_round_off() -> None:
    """The smallest PBH margin over 20 draws with every agent unstable sits well above PBH_TOL, and the check
    does fail where it must: an unstable mode no input reaches, or no sensor sees."""
    worst = np.inf
    for seed in range(20):
        d = discretise(random_system(seed, p_unstable=1.0), TS)
        for verts in d.vertices:
            for v in verts:
                worst = min(worst, _pbh_margin(v.A, v.B), _pbh_margin(v.A.T, v.C.T))
    assert worst > 1e3 * PBH_TOL
    A = np.array([[1.1, 0.0], [0.0, 0.5]])
    assert _pbh_margin(A, np.array([[0.0], [1.0]])) <= PBH_TOL  # the unstable state unreached
    assert _pbh_margin(A.T, np.array([[0.0, 1.0]]).T) <= PBH_TOL  # the unstable state unseen
    assert _pbh_margin(A, np.array([[1.0], [0.0]])) > PBH_TOL


def test_a_refused_draw_is_redrawn_and_counted() -> None:
    """accept refuses the first two attempts: the third is returned, with redraws = 2, reproducibly."""
    calls: list[System] = []

    def refuse_two(s: System) -> str | None:
        calls.append(s)
        return "refused for the test" if len(calls) <= 2 else None

    d = draw(7, accept=refuse_two)
    assert d.redraws == 2 and len(calls) == 3 and d.system == calls[2] != calls[0]
    calls.clear()
    assert draw(7, accept=refuse_two).system == d.system
    with pytest.raises(ConfigError, match=f"{MAX_ATTEMPTS} draws refused, the last because never"):
        draw(7, accept=lambda s: "never")


def test_the_local_pbh_accepts_every_default_draw_first_time() -> None:
    assert all(draw(seed, accept=_pbh_failure).redraws == 0 for seed in range(20))


# -- bounds and spec ---------------------------------------------------------------------------------
def test_u_max_follows_the_rule() -> None:
    """One mass, one direct input, only the gain uncertain: the rule of plant/generate.py in acceleration units is
    ``u_max * min_l b_l = margin * (|a21 p0| + 2 reach / T^2)`` with ``b = g / m`` the input's entry, ``a21 = -k / m``
    and reach ``max(|p0|, |v0| T / 2)``, so the ratio lies in ``u_margin`` (to 1e-12 relative: a few roundings)."""
    spec = RandomSpec(
        agents=(1, 1), dof=(1, 1), inputs=(1, 1), uncertain=("gain",), vertices=(2, 2), p_discrete=0.0, p_lag=0.0
    )
    for seed in range(10):
        (a,) = random_system(seed, spec).agents
        p0, v0 = a.x0
        reach = max(abs(p0), abs(v0) * spec.move_time / 2)
        need = abs(a.A[0][1, 0] * p0) + 2.0 * reach / spec.move_time**2
        ratio = a.u_max[0] * min(B[1, 0] for B in a.B) / need
        assert spec.u_margin[0] * (1 - 1e-12) <= ratio <= spec.u_margin[1] * (1 + 1e-12)


@pytest.mark.parametrize(
    "bad, field",
    [
        (dict(agents=(0, 3)), "generate.agents"),
        (dict(dof=(1, 4)), "generate.dof"),
        (dict(vertices=(3, 4), uncertain=("mass",)), "generate.vertices"),
        (dict(graphs=("tree",)), "generate.graphs"),
        (dict(p_lag=1.5), "generate.p_lag"),
        (dict(mass=(0.0, 1.0)), "generate.mass"),
        (dict(Ts=-1), "generate.Ts"),
        (dict(uncertainty=(0.1, 1.0)), "generate.uncertainty"),
        (dict(colour="red"), "generate.colour"),
    ],
)
def test_a_bad_spec_is_one_line_naming_the_field(bad: dict, field: str) -> None:
    with pytest.raises(ConfigError) as e:
        draw(0, **bad)
    assert str(e.value).startswith(field) and "\n" not in str(e.value)


def test_a_bad_seed_is_refused() -> None:
    for seed in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="generate.seed"):
            draw(seed)
