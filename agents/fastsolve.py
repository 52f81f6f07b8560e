"""Re-solve a DPP cvxpy problem with Clarabel, without cvxpy's per-solve overhead.

The cvxpy problem stays the one source of truth. :class:`FastProblem` canonicalises it once
(``problem.get_problem_data(cp.CLARABEL)``, the same chain cvxpy uses to solve it) and then
*probes* the result, once:

* **Parameters to data.** DPP guarantees that the conic data Clarabel receives,
  ``(P, q, A, b)`` with ``A x + s = b, s in K``, and the objective offset ``d`` are affine in the
  parameter vector ``theta``. Evaluating cvxpy's parametrised conic program
  (``ParamConicProg.apply_parameters``) at ``theta = 0`` and at each unit vector ``e_j`` gives
  that affine map exactly; it is stored as one sparse matrix ``G`` with ``data = G [theta; 1]``
  on a fixed sparsity pattern (the union over the probes: an entry that is zero at ``0`` and at
  every ``e_j`` is zero everywhere, by affinity).
* **Solution to variables.** cvxpy's inversion of the primal solution (reshapes, the symmetric
  reconstruction of ``Q``, ...) is linear in Clarabel's ``x``; pushing each unit vector
  through the chain's inverse, once, gives a sparse matrix per variable.

:func:`compile_problem` stores both maps in a :class:`~rdlmpc.agents.compiled.CompiledProblem`,
which solves without cvxpy. Each :meth:`FastProblem.solve` reads the Parameters' current
values, forms the data by one sparse product, builds a new ``clarabel.DefaultSolver`` with
the settings it was compiled with (Clarabel's defaults updated by ``solver_opts``, as
``problem.solve(solver=cp.CLARABEL, **solver_opts)`` would) and writes the variables'
``.value`` as ``problem.solve`` would. Explicit zeros are dropped from ``P`` and ``A``, as cvxpy
does, so Clarabel sees the same sparsity (hence the same chordal decomposition and KKT
ordering) as through cvxpy. The data are summed in another order than cvxpy sums them, so the
two paths agree to rounding, not bit for bit (``tests/test_fastsolve.py``).

Status mapping and side effects follow cvxpy: a solution is written for ``optimal``,
``optimal_inaccurate`` and ``user_limit``; the variables become ``None`` for the infeasible and
unbounded statuses; ``solver_error`` raises :class:`cvxpy.SolverError` and leaves the values
untouched. A solve is a pure function of the parameter values: the same input gives the same bits, whatever was
solved before (no warm start; Clarabel's
interior-point method has none), so a node reproduces the in-process reference loop.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy import settings as cps
from cvxpy.lin_ops import lin_op
from cvxpy.reductions.solution import Solution
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

from .compiled import (
    NONFINITE_DATA,
    CompiledProblem,
    ParamSlot,
    Solved,
    finite_data,
    is_solver_panic,
    report_panic,
    solver_guard,
)

_CONSTANT_ID = lin_op.CONSTANT_ID
#: cvxpy releases (major.minor) whose internals this module was checked with: the parametrised
#: conic program (``data[PARAM_PROB]``: ``apply_parameters``, ``param_id_to_col``,
#: ``total_param_size``, ``P``), ``inverse_data[-1][CLARABEL.VAR_ID]``, ``lin_op.CONSTANT_ID`` and
#: ``Solution``. None of them is public API: ``tests/test_fastsolve.py`` fails on any other release
#: until it is checked (the test files of fastsolve and compiled pass) and added here.
CVXPY_CHECKED = ("1.9",)
_FAILED_MSG = "Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."


def cvxpy_internals_missing() -> list[str]:
    """The cvxpy internals this module uses that the installed cvxpy lacks (empty: all there)."""
    from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ParamConeProg

    missing = [
        f"{owner.__name__}.{name}"
        for owner, name in ((ParamConeProg, "apply_parameters"), (CLARABEL, "VAR_ID"), (cps, "PARAM_PROB"))
        if not hasattr(owner, name)
    ]
    return missing + ([] if hasattr(lin_op, "CONSTANT_ID") else ["cvxpy.lin_ops.lin_op.CONSTANT_ID"])


def _pattern_map(
    mats: list[sp.csc_matrix], shape: tuple[int, int], upper: bool = False
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix]:
    """Fixed CSC pattern (indices, indptr) covering every probe, and ``G`` with values = ``G @ [theta; 1]``.

    ``mats[0]`` is the data at ``theta = 0``, ``mats[1 + j]`` at ``theta = e_j``. The pattern is
    every entry nonzero in some probe, in CSC order; ``G``'s column j is probe j's values there
    minus the base's (0 where a probe has no entry), its last column the base. Each probe is read
    once as (linear index, value) pairs and scattered (no ``scipy.sparse`` indexing per probe, which
    made compiling the bulk of a short run's CPU); the arithmetic is the subtraction it always was.
    """
    n_rows = int(shape[0])
    entries = [_entries(m, n_rows, upper) for m in mats]
    union = np.unique(np.concatenate([lin[v != 0] for lin, v in entries])) if entries else np.zeros(0, np.int64)
    rows, cols = union % n_rows, union // n_rows
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=int(shape[1])))]).astype(np.int32)
    indices = rows.astype(np.int32)

    def on_union(lin: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.zeros(union.size)
        pos = np.searchsorted(union, lin)
        hit = pos < union.size
        hit[hit] = union[pos[hit]] == lin[hit]  # an entry zero in every probe is not in the pattern
        out[pos[hit]] = v[hit]
        return out

    base = on_union(*entries[0])
    coef = np.empty((union.size, len(mats)))
    for j, (lin, v) in enumerate(entries[1:]):
        coef[:, j] = on_union(lin, v) - base
    coef[:, -1] = base
    return indices, indptr, sp.csr_matrix(coef)


def _entries(m: sp.spmatrix, n_rows: int, upper: bool) -> tuple[np.ndarray, np.ndarray]:
    """``m`` as (linear CSC index ``col * n_rows + row``, value), duplicates summed; only ``row <= col``
    when ``upper`` (Clarabel takes P's upper triangle)."""
    c = sp.coo_matrix(m)
    c.sum_duplicates()
    r, k, v = c.row.astype(np.int64), c.col.astype(np.int64), np.asarray(c.data, dtype=float)
    if upper:
        keep = r <= k
        r, k, v = r[keep], k[keep], v[keep]
    return k * n_rows + r, v


def _vector_map(vecs: list[np.ndarray]) -> sp.csr_matrix:
    base = np.asarray(vecs[0], dtype=float).ravel()
    coef = np.empty((base.size, len(vecs)))
    for j, v in enumerate(vecs[1:]):
        coef[:, j] = np.asarray(v, dtype=float).ravel() - base
    coef[:, -1] = base
    return sp.csr_matrix(coef)


def compile_problem(problem: cp.Problem, solver_opts: dict | None = None, *, key: str = "") -> CompiledProblem:
    """Canonicalise the DPP ``problem`` once and probe it into a :class:`CompiledProblem`.

    Parameters must carry no dimension-reducing attribute (symmetric, diag, sparsity, PSD),
    which cvxpy would replace by reduced parameters. ``solver_opts`` are Clarabel settings,
    applied on top of Clarabel's defaults as ``problem.solve(solver=cp.CLARABEL, **solver_opts)``
    would. Variables are named by their cvxpy names when those are unique, else ``v<id>``.
    """
    return _compile(problem, solver_opts, key)[0]


def _compile(
    problem: cp.Problem, solver_opts: dict | None, key: str
) -> tuple[CompiledProblem, list[cp.Parameter], list[cp.Variable]]:
    """:func:`compile_problem`, with the Parameters and Variables in the compiled order.

    Long, as the two probes (module docstring) share cvxpy's canonicalisation (``data``, ``chain``,
    ``inv``) and the parameter slots; each is a short block of its own below.
    """
    if not problem.is_dpp():
        raise ValueError("FastProblem: the problem is not DPP")
    opts = dict(solver_opts or {})
    data, chain, inv = problem.get_problem_data(cp.CLARABEL, enforce_dpp=True, solver_opts=opts)
    pprob = data[cps.PARAM_PROB]
    orig = {p.id: p for p in problem.parameters()}
    slots: list[tuple[cp.Parameter, ParamSlot]] = []
    for pid, col in sorted(pprob.param_id_to_col.items(), key=lambda kv: kv[1]):
        if pid == _CONSTANT_ID:  # the column of the constant 1, always last
            continue
        if pid not in orig:
            raise NotImplementedError(
                "FastProblem: a parameter was replaced during canonicalisation "
                "(dimension-reducing attributes are not supported)"
            )
        p = orig[pid]
        slots.append((p, ParamSlot(p.name(), int(col), tuple(int(d) for d in p.shape))))
    n_theta = int(pprob.total_param_size)

    # -- probe the affine map theta -> (P, q, d, A, b) -----------------------------------------
    def probe(theta: np.ndarray):
        vals = {}
        for p, slot in slots:
            v = theta[slot.col : slot.col + slot.size]
            vals[p.id] = v.reshape(slot.shape, order="F") if slot.shape else np.array(v[0])
        if pprob.P is None:  # a conic program without quadratic objective (as cvxpy: P = 0)
            q, d, A, b = pprob.apply_parameters(vals, keep_zeros=True)
            P = sp.csc_matrix((np.size(q), np.size(q)))
        else:
            P, q, d, A, b = pprob.apply_parameters(vals, keep_zeros=True, quad_obj=True)
        return sp.csc_matrix(P), np.asarray(q, float), float(d), sp.csc_matrix(-A), np.asarray(b, float)

    probes = [probe(np.zeros(n_theta))]
    for j in range(n_theta):
        e = np.zeros(n_theta)
        e[j] = 1.0
        probes.append(probe(e))
    n_x = probes[0][1].size
    arrays: dict[str, object] = {}
    arrays["P_idx"], arrays["P_ptr"], arrays["GP"] = _pattern_map([pr[0] for pr in probes], (n_x, n_x), upper=True)
    arrays["A_idx"], arrays["A_ptr"], arrays["GA"] = _pattern_map([pr[3] for pr in probes], probes[0][3].shape)
    arrays["Gq"] = _vector_map([pr[1] for pr in probes])
    arrays["Gb"] = _vector_map([pr[4] for pr in probes])
    arrays["Gd"] = _vector_map([np.array([pr[2]]) for pr in probes])

    # -- probe the (linear) primal inversion x -> variable values ------------------------------
    reds, invs = chain.reductions[:-1], inv[:-1]  # all but the solver's own inversion
    x_id = inv[-1][CLARABEL.VAR_ID]
    variables = list(problem.variables())

    def recover(x: np.ndarray) -> dict[int, np.ndarray]:
        sol = Solution(cps.OPTIMAL, 0.0, {x_id: x}, {}, {})
        for r, iv in reversed(list(zip(reds, invs))):
            sol = r.invert(sol, iv)
        return {v.id: np.asarray(sol.primal_vars[v.id], dtype=float) for v in variables}

    zero = recover(np.zeros(n_x))
    if any(np.any(z != 0) for z in zero.values()):
        raise NotImplementedError("FastProblem: the primal inversion is not linear")
    cols: dict[int, list[np.ndarray]] = {v.id: [] for v in variables}
    for j in range(n_x):
        e = np.zeros(n_x)
        e[j] = 1.0
        r = recover(e)
        for v in variables:
            cols[v.id].append(r[v.id].ravel(order="F"))
    vnames = [v.name() for v in variables]
    names = vnames if len(set(vnames)) == len(vnames) else [f"v{v.id}" for v in variables]
    for v, name in zip(variables, names):
        arrays[f"X.{name}"] = sp.csr_matrix(np.column_stack(cols[v.id]) if cols[v.id] else np.zeros((v.size, 0)))
    dims = data["dims"]
    cones = (
        ([("zero", int(dims.zero))] if dims.zero else [])
        + ([("nonneg", int(dims.nonneg))] if dims.nonneg else [])
        + [("soc", int(d)) for d in dims.soc]
        + [("psd", int(d)) for d in dims.psd]
        + [("exp", 0)] * int(dims.exp)
        + [("pow", float(a)) for a in dims.p3d]
    )
    compiled = CompiledProblem(
        params=tuple(sl for _, sl in slots),
        variables=tuple((name, tuple(int(d) for d in v.shape)) for v, name in zip(variables, names)),
        n_x=n_x,
        A_shape=tuple(probes[0][3].shape),
        cones=tuple(cones),
        settings=tuple((k, v) for k, v in opts.items() if k != "use_quad_obj"),
        arrays=arrays,
        key=key,
    )
    return compiled, [p for p, _ in slots], variables


class FastProblem:
    """A DPP cvxpy ``problem`` re-solved by calling Clarabel directly.

    Parameters
    ----------
    problem : cvxpy.Problem
        Must be DPP (see :func:`compile_problem`).
    solver_opts : dict, optional
        Clarabel settings, as for :func:`compile_problem`.

    Attributes (after :meth:`solve`)
    --------------------------------
    status : str
        cvxpy status string.
    value : float
        Objective value (with cvxpy's constant offset), ``nan`` without a solution.
    solve_time : float
        Seconds, as reported by Clarabel.
    iterations : int
        Clarabel's iteration count.
    """

    def __init__(self, problem: cp.Problem, solver_opts: dict | None = None) -> None:
        self.problem = problem
        self.compiled, self._params, self._vars = _compile(problem, solver_opts, "")
        self.n_x = self.compiled.n_x
        self.status: str | None = None
        self.value = float("nan")
        self.solve_time = 0.0
        self.iterations = 0

    def theta(self) -> np.ndarray:
        """The parameter vector ``[theta; 1]`` from the Parameters' current values (cvxpy's order)."""
        # by position, not by name: cvxpy names need not be unique
        th = np.empty(sum(s.size for s in self.compiled.params) + 1)
        for p, slot in zip(self._params, self.compiled.params):
            if p.value is None:
                raise ValueError(f"FastProblem: parameter {p.name()} has no value")
            th[slot.col : slot.col + slot.size] = np.asarray(p.value, dtype=float).ravel(order="F")
        th[-1] = 1.0
        return th

    def data(self, theta: np.ndarray | None = None):
        """Clarabel's ``(P, q, A, b)`` (``P`` upper triangle) and the offset ``d`` at ``theta``."""
        return self.compiled.data(self.theta() if theta is None else theta)

    def solve(self) -> str:
        """Solve at the Parameters' current values; write the variables; return cvxpy's status."""
        sol = self.compiled.solve_theta(self.theta())
        self.solve_time, self.iterations, self.status = sol.solve_time, sol.iterations, sol.status
        if sol.status in cps.ERROR:
            msg = _FAILED_MSG + (f" ({sol.error})" if sol.error else "")
            raise cp.SolverError(msg)
        if sol.values is not None:
            for v, (name, _) in zip(self._vars, self.compiled.variables):
                v.save_value(sol.values[name])
        else:
            for v in self._vars:
                v.save_value(None)
        self.value = sol.objective
        return sol.status


def solve_cvxpy(
    problem: cp.Problem,
    params: dict[str, cp.Parameter],
    variables: dict[str, cp.Variable],
    values: dict,
    solver_opts: dict | None = None,
) -> Solved:
    """``problem.solve`` (Clarabel, DPP) at named parameter ``values``; the variables by name. Non-finite
    values are refused before cvxpy (which raises on them), as the compiled path refuses them."""
    if not finite_data(*(np.asarray(values[name], dtype=float) for name in params)):
        return Solved(f"solver_error: {NONFINITE_DATA}", True, 0.0, None)
    for name, p in params.items():
        p.value = values[name]
    status, failed, t = solve_with(problem, None, solver_opts)
    out = None
    if not failed and status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE, cp.USER_LIMIT):
        out = {name: v.value for name, v in variables.items()}
        if any(val is None for val in out.values()):
            out = None
    return Solved(status, failed, t, out)


def solve_with(
    problem: cp.Problem, fast: "FastProblem | None", solver_opts: dict | None = None
) -> tuple[str, bool, float]:
    """Solve ``problem`` with Clarabel, directly (``fast``) or through cvxpy; never raises.

    ``solver_opts`` are the Clarabel settings of the cvxpy path; ``fast`` carries its own (the
    ones it was compiled with).

    Returns ``(status, failed, solve_time)``. ``failed`` is True after a solver error: the
    variables then still hold the previous solve's values, which must not be read.
    """
    failed = False
    try:
        if fast is not None:
            status = fast.solve()
        else:
            with solver_guard():
                problem.solve(solver=cp.CLARABEL, enforce_dpp=True, **(solver_opts or {}))
            status = str(problem.status)
    except cp.SolverError as exc:  # a numerical failure is an outcome, not a crash
        status, failed = f"solver_error: {exc}"[:200], True
    except BaseException as exc:
        if not is_solver_panic(exc):
            raise
        status, failed = f"solver_error: {report_panic(exc)}"[:200], True
    if fast is not None:
        t = float(fast.solve_time)
    else:
        t = float(problem.solver_stats.solve_time or 0.0) if problem.solver_stats else 0.0
    return status, failed, t
