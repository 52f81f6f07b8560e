"""The fast backend (Clarabel called directly) against cvxpy's own solve path.

Tolerances. Both backends hand Clarabel the same canonicalised data (the fast path's affine
map is probed from cvxpy's own parametrised program, so its data differ from cvxpy's by
rounding, ~1e-16 relative: an entry that sums two parameters' contributions, as the
symmetrised LMI blocks do, may be summed in another order) with the same default settings
(gap and feasibility tolerances 1e-8). Each run stops within ~1e-8 of the optimal *value*, so
the objectives agree to 1e-6 relative (100x room for the feasibility tolerance's effect;
measured <= 8.2e-8). The *minimiser* of the LMI is only weakly unique (the tie-break
``1e-4 ||K||^2`` is all that pins ``K`` down, math notes section 6): a 1e-8 change in value
allows ~1e-2 relative in ``K`` (measured 1.3e-2), so ``F`` and ``K`` are not compared to the
bit; what they do, the closed loop, is compared below (measured: inputs 3.1e-5, cost 1e-7).
Within one backend a solve is a pure function of its inputs, which is what makes a node
reproduce the reference loop bit for bit (``tests/test_runtime.py``).
"""

from __future__ import annotations

import os

import cvxpy as cp
import numpy as np
import pytest

from rdlmpc.agents.fastsolve import FastProblem
from rdlmpc.agents.horizon_qp import HorizonQP
from rdlmpc.agents.lmi import AgentLMI
from rdlmpc.agents.methods import MethodParams
from rdlmpc.agents.rdlmpc_params import RDLMPCParams
from rdlmpc.agents.reference import simulate
from rdlmpc.plant.discrete import discretise
from rdlmpc.plant.model import ChainSpec
from rdlmpc.plant.plant import Scenario
from rdlmpc.plant.validate import ConfigError

RTOL = 1e-6
#: cvxpy statuses of a solve that gives no certified answer.
NOT_SOLVED = ("infeasible", "infeasible_inaccurate", "solver_error", "user_limit", "unbounded", "unbounded_inaccurate")


@pytest.fixture(scope="module")
def chain():
    return discretise(ChainSpec(), 0.1)


def _lmis(chain, i=1):
    v = chain.vertices[i]
    n, m = v[0].B.shape
    args = (v, np.eye(n), np.eye(m), np.array([4.0]))
    return AgentLMI(*args, backend="fast"), AgentLMI(*args, backend="cvxpy")


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(1.0, float(np.max(np.abs(b))) if b.size else 1.0)
    return float(np.max(np.abs(a - b))) <= rtol * scale if a.size else True


def test_backend_is_validated(chain):
    v = chain.vertices[0]
    with pytest.raises(ValueError, match="backend"):
        AgentLMI(v, np.eye(2), np.eye(1), np.array([4.0]), backend="scs")
    with pytest.raises(ValueError, match="backend"):
        HorizonQP(chain.nominal[0], np.eye(2), np.eye(1), np.eye(1), np.array([4.0]), 5, backend="osqp")
    with pytest.raises(ConfigError, match="rd_lmpc.backend"):
        RDLMPCParams(backend="nope")
    assert RDLMPCParams().backend == "fast"


@pytest.mark.parametrize("i", [0, 1])  # an end link (one neighbour) and a middle one (two)
def test_lmi_backends_agree_on_random_states(chain, i):
    fast, ref = _lmis(chain, i)
    rng = np.random.default_rng(i)
    n_ok = n_bad = n_agree = 0
    for _ in range(25):
        x = rng.normal(size=2) * 10.0 ** rng.uniform(-4, 0)
        beta = float(rng.uniform(0.01, 2.0)) * float(x @ x) + 1e-12
        ab = float(rng.uniform(0.02, 0.5))
        a, b = fast.solve(x, ab, beta), ref.solve(x, ab, beta)
        assert a.ok == b.ok, (a.solver_status, b.solver_status)
        if not b.ok:
            # An infeasible instance: the interior-point method ends with a certificate of
            # infeasibility or, rounding ~1e-16 apart, with a numerical error (seen with
            # scipy 1.17 / numpy 2.4: infeasible on one path, NumericalError on the other).
            # Both refuse the instance; which one is not part of the contract.
            assert a.solver_status.split(":")[0] in NOT_SOLVED and b.solver_status.split(":")[0] in NOT_SOLVED
            n_agree += a.solver_status == b.solver_status
            n_bad += 1
            continue
        n_ok += 1
        s2 = float(x @ x)  # the problem is solved on x / ||x||: compare normalised objectives
        obj_a, obj_b = a.gamma / s2 + 1e-4 * np.sum(a.K**2), b.gamma / s2 + 1e-4 * np.sum(b.K**2)
        assert abs(obj_a - obj_b) <= RTOL * max(1.0, abs(obj_b))
        assert abs(a.gamma - b.gamma) <= RTOL * abs(b.gamma)
    assert n_ok >= 15  # the rest are infeasible (random beta), refused by both
    assert n_agree >= n_bad - 2  # and nearly always with the same status


def test_qp_backends_agree_on_random_states(chain, monkeypatch):
    monkeypatch.setattr("rdlmpc.agents.horizon_qp.separable_weights", lambda S, m: None)  # Clarabel on both
    model = chain.nominal[1]
    n, m, p, H = 2, 1, model.D.shape[1], 20
    args = (model, np.eye(n), np.eye(m), 0.01 * np.eye(m), np.array([4.0]), H)
    fast, ref = HorizonQP(*args, backend="fast"), HorizonQP(*args, backend="cvxpy")
    lmi, _ = _lmis(chain, 1)
    rng = np.random.default_rng(7)
    for _ in range(20):
        x = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 0)
        z = rng.normal(size=(H, p)) * 0.3 * np.linalg.norm(x)
        sol = lmi.solve(x, 0.1, max(2.0 * float(np.max(np.sum(z**2, axis=1))), 0.01 * float(x @ x)))
        assert sol.ok
        P = sol.gamma * np.linalg.inv(sol.Q)
        a, b = fast.solve(x, z, P, sol.Q), ref.solve(x, z, P, sol.Q)
        assert a.status == b.status and a.ok == b.ok
        assert _close(a.u, b.u) and _close(a.x, b.x)


def test_infeasible_lmi_is_not_ok_in_both(chain):
    # alpha beta close to 1 leaves (1 - alpha beta) Q ~ 0 in the decrease LMI while the open-loop
    # unstable link needs a real decrease: infeasible, whatever the backend.
    fast, ref = _lmis(chain, 1)
    x = np.array([0.1, 0.0])
    for lmi in (fast, ref):
        sol = lmi.solve(x, 1.0 - 1e-9, 1e3)
        assert not sol.ok
        assert sol.solver_status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE) or sol.solver_status.startswith(
            "solver_error"
        )
    assert fast.solve(x, 1.0 - 1e-9, 1e3).solver_status == ref.solve(x, 1.0 - 1e-9, 1e3).solver_status


def test_fast_problem_statuses_and_values():
    p = cp.Parameter(nonneg=True)
    x = cp.Variable(2)
    feas = cp.Problem(cp.Minimize(cp.sum_squares(x) + x[0]), [x >= p])
    infeas = cp.Problem(cp.Minimize(cp.sum(x)), [x >= p + 1, x <= p])
    unb = cp.Problem(cp.Minimize(cp.sum(x)), [x <= p])
    p.value = 0.5
    fp = FastProblem(feas)
    assert fp.solve() == cp.OPTIMAL
    assert np.allclose(x.value, [0.5, 0.5]) and fp.value == pytest.approx(0.5**2 * 2 + 0.5)
    assert fp.solve_time > 0 and fp.iterations > 0
    fi = FastProblem(infeas)
    assert fi.solve() == cp.INFEASIBLE and x.value is None
    infeas.solve(solver=cp.CLARABEL)
    assert infeas.status == cp.INFEASIBLE
    assert FastProblem(unb).solve() == cp.UNBOUNDED
    with pytest.raises(ValueError, match="DPP"):
        FastProblem(cp.Problem(cp.Minimize(p * p * cp.sum(x)), [x >= 0]))


def test_repeated_solves_are_bitwise_identical(chain):
    fast, _ = _lmis(chain, 1)
    model = chain.nominal[1]
    qp = HorizonQP(model, np.eye(2), np.eye(1), 0.01 * np.eye(1), np.array([4.0]), 20)
    x, z = np.array([0.07, -0.01]), np.full((20, model.D.shape[1]), 0.02)
    first = fast.solve(x, 0.1, 0.01)
    P = first.gamma * np.linalg.inv(first.Q)
    q1 = qp.solve(x, z, P, first.Q)
    fast.solve(np.array([0.3, 0.2]), 0.2, 0.5)  # something else in between: no state may carry over
    qp.solve(np.array([0.3, 0.2]), z * 3, 2 * P, first.Q)
    again = fast.solve(x, 0.1, 0.01)
    q2 = qp.solve(x, z, P, first.Q)
    for f in ("gamma", "Q", "Y", "K"):
        assert np.array_equal(getattr(first, f), getattr(again, f))
    assert np.array_equal(q1.u, q2.u) and np.array_equal(q1.x, q2.x)


def test_closed_loop_same_with_both_backends(monkeypatch):
    """Clarabel on both backends: the fast backend's dense QP path (DAQP, ``agents/denseqp.py``) switched off, so
    the tolerances below are those of one solver on data equal up to rounding (``tests/test_denseqp.py`` holds the
    dense path against Clarabel)."""
    monkeypatch.setattr("rdlmpc.agents.horizon_qp.separable_weights", lambda S, m: None)
    sc = Scenario(duration=5)
    a = simulate(sc, "rd-lmpc", MethodParams(rd_lmpc=RDLMPCParams(backend="fast")))
    b = simulate(sc, "rd-lmpc", MethodParams(rd_lmpc=RDLMPCParams(backend="cvxpy")))
    # measured: states 3.1e-6, inputs 3.1e-5 (module docstring); 30x room. The cost, 1e-7 relative before the
    # certified input's interval on the error ball and the kappa rule, is 2.2e-5 since (the solvers' 1e-8
    # differences move the interval's ends): 1e-4, what the states' bound allows for a cost quadratic in them.
    assert np.max(np.abs(a.x - b.x)) <= 1e-4 and np.max(np.abs(a.u - b.u)) <= 1e-3
    assert abs(a.cost() / b.cost() - 1.0) <= 1e-4
    assert [[c.status for c in r] for r in a.certificates] == [[c.status for c in r] for r in b.certificates]


@pytest.mark.timeout(120)
def test_central_mpc_backends_agree() -> None:
    """C-MPC through Clarabel directly equals C-MPC through cvxpy on one step (1e-6 relative:
    the same data reach Clarabel up to float64 round-off, with its 1e-8 stopping tolerances)."""
    from rdlmpc.agents.build import central_agent
    from rdlmpc.plant.discrete import discretise
    from rdlmpc.protocol.config import preset

    out = {}
    for backend in ("cvxpy", "fast"):
        c = preset("paper").replace(c_mpc={"backend": backend})
        agent = central_agent(discretise(c.chain, c.run.Ts), c.noise, c.method_params)
        out[backend] = agent.decide(0, c.chain.output_matrix() @ c.chain.x0_vector())
    a, b = out["cvxpy"], out["fast"]
    assert a.certificate.status == b.certificate.status == "optimal"
    np.testing.assert_allclose(b.u, a.u, rtol=1e-6)
    np.testing.assert_allclose(b.certificate.gamma, a.certificate.gamma, rtol=1e-6)


#: An end link's LMI on which Clarabel 0.11 panicked on AMD EPYC ("Eigval error" in the PSD cone's step
#: length) when asked for 1e-12 tolerances; it does not on an Intel Xeon. Exact floats, but for the input rows:
#: the paper's sqrt2 on both rows (Young at theta = 1), once inside the block and now in the two Parameters.
PANIC_VALUES = {
    "x_normalised": [0.8420650268890263, -0.5393760195729723],
    "one_minus_alpha_beta": 0.85,
    "error_shape": [[0.0, 0.0], [0.0, 0.0]],
    "alpha": 0.17182025381822064,
    "inverse_input_bound_y": [2**0.5 * 0.0224563109476436],
    "inverse_input_bound_k": [2**0.5 * 0.0224563109476436],
    "beta_inv": 1.1454683587881378,
}
TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10, "max_iter": 400}


class PanicException(BaseException):
    """Stands in for pyo3's ``PanicException`` (a Rust panic inside Clarabel): a BaseException, not an
    Exception, recognised by its name (``is_solver_panic``), as the real one is."""


def test_a_solver_panic_is_a_solver_error_on_both_backends(chain, monkeypatch):
    """pyo3's PanicException is a BaseException: ``except Exception`` would let it end the node.
    Both paths must report it as ``solver_error`` and return, and nothing else of that kind (a
    KeyboardInterrupt) may be swallowed. The panic is injected: which instances make Clarabel
    panic depends on the CPU (an instance that panics on AMD EPYC solves on an Intel Xeon), so a
    real one is only an opt-in canary (``test_real_panic_canary``)."""
    import clarabel

    from rdlmpc.agents.fastsolve import solve_cvxpy

    fast, ref = _lmis(chain, 0)
    values = {**fast._fixed, **{k: np.asarray(v) if isinstance(v, list) else v for k, v in PANIC_VALUES.items()}}

    def raiser(exc: BaseException):
        def boom(*_a, **_k):
            raise exc

        return boom

    with monkeypatch.context() as m:
        m.setattr(clarabel, "DefaultSolver", raiser(PanicException("Eigval error: Eigen(1)")))
        got = fast.solver.compiled.solve(values)
        # refinement off (SOLVER_SETTINGS): the panicking solve is tried once more with it on, which panics too here
        assert got.status == "solver_error" and got.error == (
            "PanicException: Eigval error: Eigen(1); PanicException: Eigval error: Eigen(1)"
        )
        lmi = fast.solve(np.array(PANIC_VALUES["x_normalised"]), 0.15, 1.0)  # the whole agent path
        assert not lmi.ok and lmi.solver_status.startswith("solver_error")
        m.setattr(clarabel, "DefaultSolver", raiser(KeyboardInterrupt()))
        with pytest.raises(KeyboardInterrupt):  # only the panic is caught
            fast.solver.compiled.solve(values)
    with monkeypatch.context() as m:
        m.setattr(cp.Problem, "solve", raiser(PanicException("Eigval error")))
        res = solve_cvxpy(ref.solver.problem, ref.solver._params, ref.solver._vars, values, TIGHT)
        assert res.failed and res.status.startswith("solver_error: PanicException")
        m.setattr(cp.Problem, "solve", raiser(KeyboardInterrupt()))
        with pytest.raises(KeyboardInterrupt):
            solve_cvxpy(ref.solver.problem, ref.solver._params, ref.solver._vars, values, TIGHT)


@pytest.mark.skipif(os.environ.get("RDLMPC_CANARY") != "1", reason="opt-in canary: RDLMPC_CANARY=1")
def test_real_panic_canary(chain):
    """Whether Clarabel still panics on the instance found on AMD EPYC (Clarabel 0.11, 1e-12 tolerances).

    Opt-in, because it is a property of the CPU and the library versions, not of this project: it
    reports both, and passes either way once the panic is handled (a panic must be a solver_error)."""
    import dataclasses
    import platform

    import clarabel

    fast, _ = _lmis(chain, 0)
    values = {**fast._fixed, **{k: np.asarray(v) if isinstance(v, list) else v for k, v in PANIC_VALUES.items()}}
    cp_ = dataclasses.replace(fast.solver.compiled, settings=fast.solver.compiled.settings + tuple(TIGHT.items()))
    got = cp_.solve(values)
    cpu = next(
        (line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
        platform.processor(),
    )
    print(f"canary: {cpu}, clarabel {clarabel.__version__}, numpy {np.__version__}: status {got.status} {got.error}")
    assert got.status != "solver_error" or got.error.startswith("PanicException")


def test_the_cvxpy_internals_are_those_checked() -> None:
    """Fails loudly on a cvxpy release the private API use of agents/fastsolve.py was not checked with."""
    import cvxpy

    from rdlmpc.agents.fastsolve import CVXPY_CHECKED, cvxpy_internals_missing

    missing = cvxpy_internals_missing()
    assert not missing, f"cvxpy {cvxpy.__version__} lacks the internals agents/fastsolve.py uses: {missing}"
    release = ".".join(cvxpy.__version__.split(".")[:2])
    assert release in CVXPY_CHECKED, (
        f"cvxpy {cvxpy.__version__}: agents/fastsolve.py uses cvxpy internals (apply_parameters, "
        f"inverse_data[-1][CLARABEL.VAR_ID], lin_op.CONSTANT_ID) checked only with {CVXPY_CHECKED}; run "
        f"tests/test_fastsolve.py and tests/test_compiled.py with this release, then add {release!r} to "
        f"CVXPY_CHECKED (or pin cvxpy in pyproject.toml)"
    )
