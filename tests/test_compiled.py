"""Compiled problems (``agents/compiled.py``) and their disk cache (``protocol/problemcache.py``).

What must hold: a compiled problem saved and loaded solves to the same bits; agents of the same
shape share one problem (three for any chain of three links or more); an agent process that
finds its problems on disk never imports cvxpy; a corrupt cache file is compiled again, never
trusted; the status table is cvxpy's.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rdlmpc.agents.build import link_agent
from rdlmpc.agents.compiled import SOLVER_SETTINGS, STATUS_MAP, CompiledProblem, ProblemCache
from rdlmpc.agents.horizon_qp import HorizonQP
from rdlmpc.agents.lmi import AgentLMI
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.problemcache import DiskProblemCache, precompile

CHAIN = discretise(ChainSpec(), 0.1)


def test_status_table_is_cvxpys() -> None:
    from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

    assert STATUS_MAP == dict(CLARABEL.STATUS_MAP)


@pytest.mark.timeout(60)
def test_round_trip_solves_to_the_same_bits() -> None:
    """to_bytes / from_bytes keeps every array exactly, so the same Clarabel call gives the same x."""
    cache = ProblemCache()
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), np.array([4.0]), cache=cache)
    again = CompiledProblem.from_bytes(lmi.solver.compiled.to_bytes())
    assert again.key == lmi.solver.compiled.key and again.params == lmi.solver.compiled.params
    first = lmi.solve(np.array([0.07, -0.02]), 0.15, 0.005)
    lmi.solver.compiled = again
    second = lmi.solve(np.array([0.07, -0.02]), 0.15, 0.005)
    assert first.ok and second.ok
    for f in ("gamma", "Q", "Y", "K"):
        assert np.array_equal(getattr(first, f), getattr(second, f)), f


@pytest.mark.timeout(60)
def test_list_hand_off_is_the_scipy_hand_off(monkeypatch) -> None:
    """Clarabel given the data as lists (``_Csc``, zeros dropped by us) returns the bits it returns
    given ``scipy.sparse`` matrices with ``eliminate_zeros`` (the path cvxpy takes), for the LMI
    (its pattern holds explicit zeros at these values) and the QP; both carry :data:`SOLVER_SETTINGS`."""
    import clarabel

    cache = ProblemCache()
    # the QP through Clarabel: a separable Lasso weight would send it to DAQP (agents/denseqp.py)
    monkeypatch.setattr("rdlmpc.agents.horizon_qp.separable_weights", lambda S, m: None)
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), np.array([4.0]), cache=cache)
    qp = HorizonQP(CHAIN.nominal[1], np.eye(2), np.eye(1), 0.01 * np.eye(1), np.array([4.0]), 20, cache=cache)
    seen: list[tuple[CompiledProblem, np.ndarray]] = []
    solve_theta = CompiledProblem.solve_theta
    monkeypatch.setattr(
        CompiledProblem, "solve_theta", lambda self, th: seen.append((self, th)) or solve_theta(self, th)
    )
    sol = lmi.solve(np.array([0.07, -0.02]), 0.15, 0.005)
    assert sol.ok
    qp.solve(np.array([0.07, -0.02]), np.zeros((20, qp.p)), sol.gamma * np.linalg.inv(sol.Q), sol.Q)
    monkeypatch.undo()
    assert [c.key for c, _ in seen] == [lmi.solver.compiled.key, qp.solver.compiled.key]
    for cp_, th in seen:
        assert cp_.settings == SOLVER_SETTINGS
        P, q, A, b, _ = cp_.data(th)
        zeros = int(np.sum(A.data == 0) + np.sum(P.data == 0))
        P.eliminate_zeros()
        A.eliminate_zeros()
        via_scipy = clarabel.DefaultSolver(P, q, A, b, cp_.solver_cones(), cp_.clarabel_settings()).solve()
        name = cp_.variables[0][0]
        direct = cp_.solve_theta(th)
        assert np.array_equal(
            np.asarray(direct.values[name]).ravel(order="F"), cp_.arrays[f"X.{name}"] @ np.asarray(via_scipy.x)
        ), cp_.key
        if cp_ is lmi.solver.compiled:
            assert zeros > 0  # the zero-dropping branch is exercised


@pytest.mark.timeout(60)
def test_data_map_is_the_sparse_product_bit_for_bit() -> None:
    """The per-solve affine map (one ``bincount``) gives the bits of ``G @ theta`` through
    ``scipy.sparse`` for every datum, and the variables those of ``X @ x``, on random vectors
    whose entries span 16 orders of magnitude (so a changed summation order would show)."""
    cache = ProblemCache()
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), np.array([4.0]), cache=cache)
    qp = HorizonQP(CHAIN.nominal[1], np.eye(2), np.eye(1), 0.01 * np.eye(1), np.array([4.0]), 20, cache=cache)
    rng = np.random.default_rng(7)
    for cp_ in (lmi.solver.compiled, qp.solver.compiled):
        G, X = cp_.arrays, [cp_.arrays[f"X.{name}"] for name, _ in cp_.variables]
        for _ in range(50):
            n = G["GA"].shape[1] - 1
            th = np.append(rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n), 1.0)
            got = cp_._data_map(th)
            for k, v in zip(("GP", "GA", "Gq", "Gb", "Gd"), got):
                assert np.array_equal(v, G[k] @ th), k
            x = rng.standard_normal(cp_.n_x)
            for Xv, v in zip(X, cp_._x_map(x)):
                assert np.array_equal(v, Xv @ x)


def test_row_map_sums_each_row_in_the_csr_order() -> None:
    """On random matrices with up to 30 terms per row (the compiled problems have one or two), the
    bincount map equals ``scipy.sparse``'s product to the bit: same terms, same order, from 0.0."""
    import scipy.sparse as sp

    from rdlmpc.agents.compiled import _RowMap

    rng = np.random.default_rng(3)
    for _ in range(20):
        A = sp.random(40, 60, density=0.5, format="csr", random_state=rng)
        A.data *= 10.0 ** rng.uniform(-8, 8, A.nnz)
        B = sp.random(7, 60, density=0.2, format="csr", random_state=rng)
        v = rng.standard_normal(60) * 10.0 ** rng.uniform(-8, 8, 60)
        a, b = _RowMap([A, B])(v)
        assert np.array_equal(a, A @ v) and np.array_equal(b, B @ v)


def test_zero_dropping_is_a_pure_function_of_the_values() -> None:
    """The reduced pattern kept per zero mask: the same lists as computed afresh, whatever came before."""
    cache = ProblemCache()
    lmi = AgentLMI(CHAIN.vertices[1], np.eye(2), np.eye(1), np.array([4.0]), cache=cache)
    cp_ = lmi.solver.compiled
    vA = cp_._data_map(
        cp_.theta(
            {
                **lmi._fixed,
                "x_normalised": np.array([0.6, -0.8]),
                "alpha": 2.0,
                "error_shape": np.zeros((2, 2)),
                "one_minus_alpha_beta": 0.85,
                "beta_inv": 10.0,
                "inverse_input_bound_y": np.array([0.5]),
                "inverse_input_bound_k": np.array([0.5]),
            }
        )
    )[1]
    assert np.any(vA == 0.0)
    other = vA.copy()
    other[other == 0.0] = 1.0  # another mask: no zeros at all
    drop = cp_._A_drop
    first = drop(vA)
    drop(other)
    again = drop(vA)
    fresh = type(drop)(cp_.arrays["A_idx"], cp_.arrays["A_ptr"], cp_.A_shape)(vA)
    for a in (first, again):
        assert (a.indptr, a.indices, a.data) == (fresh.indptr, fresh.indices, fresh.data)
    A = sp_csc(vA, cp_)
    A.eliminate_zeros()
    assert fresh.indptr == A.indptr.tolist() and fresh.indices == A.indices.tolist() and fresh.data == A.data.tolist()
    full = drop(other)
    assert len(full.data) == len(other) and full.indices == cp_.arrays["A_idx"].tolist()


def sp_csc(values: np.ndarray, cp_: CompiledProblem):
    import scipy.sparse as sp

    return sp.csc_matrix((values, cp_.arrays["A_idx"].copy(), cp_.arrays["A_ptr"].copy()), shape=cp_.A_shape)


@pytest.mark.timeout(120)
def test_agents_of_one_shape_share_a_problem(tmp_path) -> None:
    """N = 6: end links (one neighbour) and middle links (two) need, per shape, an LMI, the LMI without
    feed-forward (K = 0, the re-solve where no input is certified) and a QP (its certified-input
    constraint has the neighbours' z): six problems; the four middle links share theirs, the two ends
    theirs. A second cache on the same directory compiles nothing and loads the six."""
    cfg = preset("paper").replace(chain={"n_links": 6, "x0": [0.1, 0.0]})
    disk = DiskProblemCache(tmp_path)
    n, _ = precompile(cfg, disk)
    assert n == 6 and disk.compiled == 6 and len(list(tmp_path.glob("*.npz"))) == 6
    assert len(list(tmp_path.glob("lmi-*.npz"))) == 4
    other = DiskProblemCache(tmp_path)
    assert precompile(cfg, other)[0] == 0 and other.loaded == 6 and not other.errors


def paper_problems(problem_cache: Path, to: Path) -> None:
    """``to`` as :func:`precompile` of the paper preset leaves a directory: its problems' files, found in (or
    compiled into) this session's cache (conftest.problem_cache) and copied, not compiled again per test.
    That precompile writes them is test_agents_of_one_shape_share_a_problem's."""

    class Keys(DiskProblemCache):  # the keys the precompile asked for
        def get(self, key, build):
            seen.add(key)
            return super().get(key, build)

    seen: set[str] = set()
    precompile(preset("paper"), Keys(problem_cache))
    for key in seen:
        shutil.copyfile(problem_cache / f"{key}.npz", to / f"{key}.npz")


@pytest.mark.timeout(120)
def test_corrupt_cache_file_is_compiled_again(tmp_path, problem_cache) -> None:
    cfg = preset("paper")
    paper_problems(problem_cache, tmp_path)
    victim = sorted(tmp_path.glob("lmi-*.npz"))[0]
    victim.write_bytes(victim.read_bytes()[:100])  # truncated, as by a crash mid-write elsewhere
    cache = DiskProblemCache(tmp_path)
    chain = discretise(cfg.system_spec, cfg.run.Ts)
    agents = [link_agent("rd-lmpc", chain, i, cfg.noise, cfg.method_params, cache) for i in range(3)]
    assert cache.compiled == 1 and len(cache.errors) == 1 and victim.name in cache.errors[0]
    d = agents[0].controller.lmi.solve(np.array([0.1, 0.0]), 0.15, 0.001)
    assert d.ok
    assert DiskProblemCache(tmp_path).load(victim.stem) is not None  # rewritten whole


@pytest.mark.timeout(120)
def test_agent_with_cached_problems_never_imports_cvxpy(tmp_path, problem_cache) -> None:
    """In a fresh interpreter: build and step an RD-LMPC agent from the disk cache; cvxpy must
    not be in sys.modules afterwards (it costs ~0.7 s and ~70 MB per agent process)."""
    paper_problems(problem_cache, tmp_path)
    code = (
        "import sys, numpy as np\n"
        "from rdlmpc.protocol.problemcache import DiskProblemCache\n"
        "from rdlmpc.agents.build import link_agent\n"
        "from rdlmpc.plant.discrete import discretise\n"
        "from rdlmpc.protocol.config import preset\n"
        "import rdlmpc.agents.node\n"
        f"cache = DiskProblemCache(__import__('pathlib').Path({str(tmp_path)!r}))\n"
        "cfg = preset('paper')\n"
        "a = link_agent('rd-lmpc', discretise(cfg.system_spec, cfg.run.Ts), 1, cfg.noise, cfg.method_params, cache)\n"
        "a.warm_up()\n"
        # the neighbours' estimates as they would arrive (an agent that never heard from a neighbour
        # holds it at variance 1, too uncertain for a certificate at 99 % confidence)
        "nb = {j: link_agent('rd-lmpc', discretise(cfg.system_spec, cfg.run.Ts), j, cfg.noise, cfg.method_params,"
        " cache).measure(0, np.array([0.1])) for j in (0, 2)}\n"
        "out = a.measure(0, np.array([0.1]))\n"
        "d = a.decide(nb)\n"
        # LMI, LMI with K = 0, QP per shape
        "assert cache.compiled == 0 and cache.loaded == 6, (cache.compiled, cache.loaded)\n"
        "assert d.certificate.status == 'optimal', d.certificate\n"
        "print('cvxpy' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=100)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


@pytest.mark.timeout(60)
def test_a_problem_being_compiled_elsewhere_is_waited_for_and_loaded_not_compiled_again(tmp_path) -> None:
    """Two processes that miss the same key compile it once: the second waits on the key's lock, then
    loads what the first stored. The test holds the lock as "the first process" and stores the problem
    only after the cache under test has missed it once, so only the lock can make it load instead of build."""
    import fcntl
    import threading

    cfg = preset("paper")
    source = ProblemCache()
    precompile(cfg, source)
    key, problem = next(iter(source._mem.items()))
    cache = DiskProblemCache(tmp_path)
    missed = threading.Event()
    load = cache.load

    def load_and_tell(k: str):
        got = load(k)
        missed.set()
        return got

    cache.load = load_and_tell  # type: ignore[method-assign]
    builds: list[int] = []
    fd = os.open(tmp_path / f".{key}.lock", os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)  # "another process" is compiling key
    result: list = []
    t = threading.Thread(target=lambda: result.append(cache.get(key, lambda: builds.append(1) or problem)))
    t.start()
    assert missed.wait(30)
    DiskProblemCache(tmp_path).store(key, problem)  # the other process stores its compile...
    os.close(fd)  # ...and releases the lock
    t.join(30)
    assert not t.is_alive() and builds == [] and cache.compiled == 0 and cache.loaded == 1
    assert result[0].key == key
