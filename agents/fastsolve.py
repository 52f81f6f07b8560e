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

Each :meth:`FastProblem.solve` then reads the Parameters' current values, forms the data by
one sparse product, builds a new ``clarabel.DefaultSolver`` with cvxpy's default settings and
writes the variables' ``.value`` as ``problem.solve`` would. Explicit zeros are dropped from
``P`` and ``A``, as cvxpy does, so Clarabel sees the same sparsity (hence the same chordal
decomposition and KKT ordering) as through cvxpy: in practice both paths give the same bits.
``reuse=True`` instead ``update``s the previous solver in place when Clarabel allows it (not
for the LMI: chordal decomposition forbids it); that saves ~0.1 ms on the QP but the result
then depends on the previous solve in the last bits, so it is off by default.

Status mapping and side effects follow cvxpy: a solution is written for ``optimal``,
``optimal_inaccurate`` and ``user_limit``; the variables become ``None`` for the infeasible and
unbounded statuses; ``solver_error`` raises :class:`cvxpy.SolverError` and leaves the values
untouched. With ``reuse=False`` (default) a solve is a pure function of the parameter values:
the same input gives the same bits, whatever was solved before (no warm start; Clarabel's
interior-point method has none), so a node reproduces the in-process reference loop.
"""

from __future__ import annotations

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy import settings as cps
from cvxpy.lin_ops import lin_op
from cvxpy.reductions.solution import Solution
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL, dims_to_solver_cones

#: Clarabel status name -> cvxpy status (cvxpy's own table).
STATUS_MAP: dict[str, str] = dict(CLARABEL.STATUS_MAP)
_CONSTANT_ID = lin_op.CONSTANT_ID
_FAILED_MSG = ("Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more "
               "information.")


def _pattern_map(mats: list[sp.csc_matrix], shape: tuple[int, int], upper: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix]:
    """Fixed CSC pattern (indices, indptr) covering every probe, and ``G`` with values = ``G @ [theta; 1]``.

    ``mats[0]`` is the data at ``theta = 0``, ``mats[1 + j]`` at ``theta = e_j``.
    """
    if upper:
        mats = [sp.triu(m, format="csc") for m in mats]
    union = abs(mats[0]).tocsc()
    for m in mats[1:]:
        union = union + abs(m)
    union = sp.csc_matrix(union)
    union.eliminate_zeros()
    union.sort_indices()
    rows = union.indices.copy()
    cols = np.repeat(np.arange(shape[1]), np.diff(union.indptr))
    base = np.asarray(sp.csc_matrix(mats[0])[rows, cols]).ravel() if rows.size else np.zeros(0)
    coef = np.empty((rows.size, len(mats)))
    for j, m in enumerate(mats[1:]):
        coef[:, j] = (np.asarray(sp.csc_matrix(m)[rows, cols]).ravel() - base) if rows.size else 0.0
    coef[:, -1] = base
    return union.indices.copy(), union.indptr.copy(), sp.csr_matrix(coef)


def _vector_map(vecs: list[np.ndarray]) -> sp.csr_matrix:
    base = np.asarray(vecs[0], dtype=float).ravel()
    coef = np.empty((base.size, len(vecs)))
    for j, v in enumerate(vecs[1:]):
        coef[:, j] = np.asarray(v, dtype=float).ravel() - base
    coef[:, -1] = base
    return sp.csr_matrix(coef)


class FastProblem:
    """A DPP cvxpy ``problem`` re-solved by calling Clarabel directly.

    Parameters
    ----------
    problem : cvxpy.Problem
        Must be DPP. Parameters must carry no dimension-reducing attribute (symmetric, diag,
        sparsity, PSD), which cvxpy would replace by reduced parameters.
    solver_opts : dict, optional
        Clarabel settings, applied on top of Clarabel's defaults exactly as cvxpy's
        ``problem.solve(solver=cp.CLARABEL, **solver_opts)`` would.
    reuse : bool
        Update the previous Clarabel solver in place when Clarabel allows it (no presolve
        reduction, no chordal decomposition). Off by default: an updated solver's answer
        differs from a fresh one's in the last bits, so results would depend on history.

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

    def __init__(self, problem: cp.Problem, solver_opts: dict | None = None, *, reuse: bool = False) -> None:
        if not problem.is_dpp():
            raise ValueError("FastProblem: the problem is not DPP")
        self.problem = problem
        self.solver_opts = dict(solver_opts or {})
        self.reuse = reuse
        data, chain, inv = problem.get_problem_data(cp.CLARABEL, enforce_dpp=True, solver_opts=self.solver_opts)
        pprob = data[cps.PARAM_PROB]
        self._cones = dims_to_solver_cones(data["dims"])
        orig = {p.id: p for p in problem.parameters()}
        self._params: list[tuple[cp.Parameter, int, int]] = []
        for pid, col in sorted(pprob.param_id_to_col.items(), key=lambda kv: kv[1]):
            if pid == _CONSTANT_ID:  # the column of the constant 1, always last
                continue
            if pid not in orig:
                raise NotImplementedError(
                    "FastProblem: a parameter was replaced during canonicalisation "
                    "(dimension-reducing attributes are not supported)")
            self._params.append((orig[pid], col, pprob.param_id_to_size[pid]))
        self._n_theta = int(pprob.total_param_size)

        # -- probe the affine map theta -> (P, q, d, A, b) -------------------------------------
        shapes = {p.id: p.shape for p, _, _ in self._params}

        def probe(theta: np.ndarray):
            vals = {}
            for p, col, size in self._params:
                v = theta[col:col + size]
                vals[p.id] = v.reshape(shapes[p.id], order="F") if shapes[p.id] else np.array(v[0])
            if pprob.P is None:  # a conic program without quadratic objective (as cvxpy: P = 0)
                q, d, A, b = pprob.apply_parameters(vals, keep_zeros=True)
                P = sp.csc_matrix((np.size(q), np.size(q)))
            else:
                P, q, d, A, b = pprob.apply_parameters(vals, keep_zeros=True, quad_obj=True)
            return sp.csc_matrix(P), np.asarray(q, float), float(d), sp.csc_matrix(-A), np.asarray(b, float)

        probes = [probe(np.zeros(self._n_theta))]
        for j in range(self._n_theta):
            e = np.zeros(self._n_theta)
            e[j] = 1.0
            probes.append(probe(e))
        n_x = probes[0][1].size
        self.n_x = n_x
        self._P_idx, self._P_ptr, self._GP = _pattern_map([pr[0] for pr in probes], (n_x, n_x), upper=True)
        self._A_idx, self._A_ptr, self._GA = _pattern_map([pr[3] for pr in probes], probes[0][3].shape)
        self._A_shape = probes[0][3].shape
        self._Gq = _vector_map([pr[1] for pr in probes])
        self._Gb = _vector_map([pr[4] for pr in probes])
        self._Gd = _vector_map([np.array([pr[2]]) for pr in probes])

        # -- probe the (linear) primal inversion x -> variable values ------------------------------
        reds, invs = chain.reductions[:-1], inv[:-1]  # all but the solver's own inversion
        x_id = inv[-1][CLARABEL.VAR_ID]
        self._vars = list(problem.variables())

        def recover(x: np.ndarray) -> dict[int, np.ndarray]:
            sol = Solution(cps.OPTIMAL, 0.0, {x_id: x}, {}, {})
            for r, iv in reversed(list(zip(reds, invs))):
                sol = r.invert(sol, iv)
            return {v.id: np.asarray(sol.primal_vars[v.id], dtype=float) for v in self._vars}

        zero = recover(np.zeros(n_x))
        if any(np.any(z != 0) for z in zero.values()):
            raise NotImplementedError("FastProblem: the primal inversion is not linear")
        cols: dict[int, list[np.ndarray]] = {v.id: [] for v in self._vars}
        for j in range(n_x):
            e = np.zeros(n_x)
            e[j] = 1.0
            r = recover(e)
            for v in self._vars:
                cols[v.id].append(r[v.id].ravel(order="F"))
        self._X = [(v, sp.csr_matrix(np.column_stack(cols[v.id]) if cols[v.id] else np.zeros((v.size, 0))))
                   for v in self._vars]

        self._settings = CLARABEL.parse_solver_opts(False, self.solver_opts)
        self._solver: clarabel.DefaultSolver | None = None
        # Whether Clarabel accepts in-place data updates for this problem (decided once, on the
        # full fixed pattern): then every solve keeps that pattern and updates one solver.
        P0, q0, A0, b0, _ = self.data(np.eye(1, self._n_theta + 1, self._n_theta).ravel())
        self.can_update = bool(reuse and clarabel.DefaultSolver(P0, q0, A0, b0, self._cones,
                                                                self._settings).is_data_update_allowed())
        self.status: str | None = None
        self.value = float("nan")
        self.solve_time = 0.0
        self.iterations = 0

    # ------------------------------------------------------------------------------------------
    def theta(self) -> np.ndarray:
        """The parameter vector ``[theta; 1]`` from the Parameters' current values (cvxpy's order)."""
        th = np.empty(self._n_theta + 1)
        for p, col, size in self._params:
            if p.value is None:
                raise ValueError(f"FastProblem: parameter {p.name()} has no value")
            th[col:col + size] = np.asarray(p.value, dtype=float).ravel(order="F")
        th[-1] = 1.0
        return th

    def data(self, theta: np.ndarray | None = None):
        """Clarabel's ``(P, q, A, b)`` (``P`` upper triangle) and the offset ``d`` at ``theta``."""
        th = self.theta() if theta is None else theta
        # Copies of the pattern: the caller may drop explicit zeros in place.
        P = sp.csc_matrix((self._GP @ th, self._P_idx.copy(), self._P_ptr.copy()), shape=(self.n_x, self.n_x))
        A = sp.csc_matrix((self._GA @ th, self._A_idx.copy(), self._A_ptr.copy()), shape=self._A_shape)
        return P, self._Gq @ th, A, self._Gb @ th, float((self._Gd @ th)[0])

    def solve(self) -> str:
        """Solve at the Parameters' current values; write the variables; return cvxpy's status."""
        P, q, A, b, d = self.data()
        try:
            solver = self._updated(P, q, A, b) if self.can_update else None
            if solver is None:
                if not self.can_update:  # the sparsity cvxpy would pass (it drops explicit zeros)
                    P.eliminate_zeros()
                    A.eliminate_zeros()
                solver = clarabel.DefaultSolver(P, q, A, b, self._cones, self._settings)
            sol = solver.solve()
        except Exception as exc:  # e.g. non-finite data: cvxpy reports it as a solver failure
            self._solver = None
            self.status = cps.SOLVER_ERROR
            raise cp.SolverError(f"{_FAILED_MSG} ({exc})") from exc
        self._solver = solver if self.can_update else None
        self.solve_time = float(sol.solve_time)
        self.iterations = int(sol.iterations)
        status = STATUS_MAP.get(str(sol.status), cps.SOLVER_ERROR)
        self.status = status
        if status in cps.ERROR:
            raise cp.SolverError(_FAILED_MSG)
        if status in cps.SOLUTION_PRESENT:
            x = np.asarray(sol.x, dtype=float)
            for v, M in self._X:
                val = M @ x
                v.save_value(val.reshape(v.shape, order="F") if v.shape else float(val[0]))
            self.value = float(sol.obj_val) + d
        else:
            for v in self._vars:
                v.save_value(None)
            self.value = float(sol.obj_val) + d if status in cps.INF_OR_UNB else float("nan")
        return status

    def _updated(self, P, q, A, b):
        """The previous solver with its data replaced, when Clarabel allows it; else ``None``."""
        s = self._solver
        if s is None:
            return None
        try:
            s.update(P=P.data, q=q, A=A.data, b=b)
        except Exception:
            return None
        return s


def solve_with(problem: cp.Problem, fast: "FastProblem | None") -> tuple[str, bool, float]:
    """Solve ``problem`` with Clarabel, directly (``fast``) or through cvxpy; never raises.

    Returns ``(status, failed, solve_time)``. ``failed`` is True after a solver error: the
    variables then still hold the previous solve's values, which must not be read.
    """
    failed = False
    try:
        if fast is not None:
            status = fast.solve()
        else:
            problem.solve(solver=cp.CLARABEL, enforce_dpp=True)
            status = str(problem.status)
    except cp.SolverError as exc:  # a numerical failure is an outcome, not a crash
        status, failed = f"solver_error: {exc}"[:200], True
    if fast is not None:
        t = float(fast.solve_time)
    else:
        t = float(problem.solver_stats.solve_time or 0.0) if problem.solver_stats else 0.0
    return status, failed, t
