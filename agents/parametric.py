"""One cvxpy formulation solved from its compiled form (no cvxpy import) or by cvxpy itself.

Kept apart from :mod:`~rdlmpc.agents.compiled` (the compiled form, which never imports cvxpy)
and :mod:`~rdlmpc.agents.fastsolve` (compiling, which does): this module imports the first at
once and the second only when it must compile or solve with cvxpy, so the two never import
each other.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from .compiled import SOLVER_ERROR, SOLVER_SETTINGS, CompiledProblem, ProblemCache, Solved

__all__ = ["ParametricSolver"]


class ParametricSolver:
    """One cvxpy formulation solved either from its compiled form (``fast``) or by cvxpy.

    Parameters
    ----------
    key : str
        :func:`problem_key` of the formulation.
    build : callable
        Returns the cvxpy problem (imports cvxpy; called only when compiling or for ``cvxpy``).
    backend : str
        ``fast``: the :class:`CompiledProblem` from ``cache`` (compiled on first use);
        ``cvxpy``: the problem built here and re-solved by ``problem.solve`` (DPP).
    cache : ProblemCache, optional
        Where compiled problems are shared; a private one if omitted.
    settings : tuple of (name, value), optional
        Clarabel settings of this problem on both backends (default :data:`SOLVER_SETTINGS`); ``key``
        must cover them (a compiled problem carries its settings).
    """

    def __init__(
        self,
        key: str,
        build: Callable[[], Any],
        backend: str,
        cache: ProblemCache | None = None,
        settings: tuple[tuple[str, Any], ...] = SOLVER_SETTINGS,
    ) -> None:
        self.key, self.backend = key, backend
        self.settings = dict(settings)
        self.compiled: CompiledProblem | None = None
        self.problem: Any = None
        if backend == "fast":

            def compile_() -> CompiledProblem:
                from .fastsolve import compile_problem  # cvxpy: only when nothing is cached

                return compile_problem(build(), dict(self.settings), key=key)

            self.compiled = (cache if cache is not None else ProblemCache()).get(key, compile_)
        else:
            self.problem = build()
            self._params = {p.name(): p for p in self.problem.parameters()}
            self._vars = {v.name(): v for v in self.problem.variables()}

    def solve(self, values: Mapping[str, Any]) -> Solved:
        """Solve at ``values`` (one per parameter name); never raises on a numerical failure."""
        if self.compiled is not None:
            s = self.compiled.solve(values)
            failed = s.status == SOLVER_ERROR
            status = f"solver_error: {s.error}"[:200] if failed else s.status
            return Solved(status, failed, s.solve_time, s.values)
        from .fastsolve import solve_cvxpy

        return solve_cvxpy(self.problem, self._params, self._vars, values, dict(self.settings))
