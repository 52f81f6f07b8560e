"""A parametrised conic program as plain arrays, solved with Clarabel without cvxpy.

The cvxpy problems of :mod:`~rdlmpc.agents.lmi` and :mod:`~rdlmpc.agents.horizon_qp` are the
one source of truth. :func:`rdlmpc.agents.fastsolve.compile_problem` canonicalises such a
problem once, with cvxpy, into a :class:`CompiledProblem`: the exact affine map from the
parameter vector ``theta`` to Clarabel's data ``(P, q, A, b)`` and the linear map from
Clarabel's ``x`` back to the named variables (module docstring of
:mod:`~rdlmpc.agents.fastsolve`). After that, solving needs numpy, scipy.sparse and Clarabel
only: an agent process that loads a compiled problem never imports cvxpy, which saves it
cvxpy's start-up time and memory (docs/performance.md, "Problem cache").

Everything that differs between agents of the same shape (the vertex models, the weights) is
a Parameter, so one compiled problem serves every agent with the same ``(n, m, p, H, ...)``;
:class:`ProblemCache` shares it, keyed by :func:`problem_key` (the structure, the source of
the builder and of the compiler, and the cvxpy and Clarabel versions). Persisting the cache
to disk is process code (:mod:`rdlmpc.protocol.problemcache`).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import importlib.util
import inspect
import io
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

#: Clarabel status name -> cvxpy status string (cvxpy's own table; a test checks they agree).
STATUS_MAP: dict[str, str] = {
    "Solved": "optimal",
    "PrimalInfeasible": "infeasible",
    "DualInfeasible": "unbounded",
    "AlmostSolved": "optimal_inaccurate",
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "user_limit",
    "MaxTime": "user_limit",
    "NumericalError": "solver_error",
    "InsufficientProgress": "solver_error",
    "Unsolved": "solver_error",
}
SOLVER_ERROR = "solver_error"
#: :attr:`CompiledSolution.error` of a solve refused before Clarabel: its data are not finite.
NONFINITE_DATA = "non-finite problem data (NaN or inf), not passed to Clarabel"
#: Clarabel settings of every problem of this package, on both backends (over Clarabel's
#: defaults, as ``problem.solve(solver=cp.CLARABEL, **settings)`` applies them).
#: Iterative refinement off: on the paper preset's QPs and LMIs it changes neither the iteration
#: count nor the accuracy, and it saves a share of Clarabel's time (measured in
#: ``docs/performance.md``). The interior-point iterates are checked against the true residuals
#: at every iteration whatever the linear solves' accuracy, so the termination tolerances still hold.
SOLVER_SETTINGS: tuple[tuple[str, Any], ...] = (("iterative_refinement_enable", False),)
#: Statuses with a primal solution (as in cvxpy: the variables get values).
SOLUTION_PRESENT = ("optimal", "optimal_inaccurate", "user_limit")

_CONES: dict[str, Callable[[Any], Any]] = {
    "zero": clarabel.ZeroConeT,
    "nonneg": clarabel.NonnegativeConeT,
    "soc": clarabel.SecondOrderConeT,
    "psd": clarabel.PSDTriangleConeT,
    "exp": lambda _: clarabel.ExponentialConeT(),
    "pow": clarabel.PowerConeT,
}


def _no_panic_report(message: str) -> None:
    """The default :func:`set_solver_hooks` ``panicked``: nothing (a process that runs solvers installs its own)."""


#: What runs around every Clarabel call and after each of its panics (:func:`set_solver_hooks`).
_HOOKS: dict[str, Callable] = {"guard": contextlib.nullcontext, "panicked": _no_panic_report}


def set_solver_hooks(guard: Callable[[], Any] | None = None, panicked: Callable[[str], None] | None = None) -> None:
    """Install the process's solver hooks: ``guard()``, a context manager around every Clarabel call (the nodes
    and the command line keep Rust's panic text off stderr with ``protocol.solverguard``); ``panicked(message)``,
    called in the solving thread after a Clarabel panic (the caller reports it in one line). This module does no
    I/O itself; by default both do nothing. None leaves a hook as it is."""
    if guard is not None:
        _HOOKS["guard"] = guard
    if panicked is not None:
        _HOOKS["panicked"] = panicked


def solver_guard():
    """The installed guard, as a context manager (:func:`set_solver_hooks`)."""
    return _HOOKS["guard"]()


def report_panic(exc: BaseException) -> str:
    """``PanicException: <message>`` of a Clarabel panic, after the ``panicked`` hook has seen it."""
    _HOOKS["panicked"](str(exc))
    return f"{type(exc).__name__}: {exc}"


def finite_data(*arrays: np.ndarray) -> bool:
    """Every entry of ``arrays`` finite (a sum is finite only if every term is: the exact check runs only
    when the sum is not, e.g. for an overflow of finite values)."""
    for v in arrays:
        if v.size and not np.isfinite(np.add.reduce(v, axis=None)) and not np.isfinite(v).all():
            return False
    return True


def is_solver_panic(exc: BaseException) -> bool:
    """True for a Rust panic inside Clarabel, raised as pyo3's ``PanicException``.

    It derives from ``BaseException``, not ``Exception``, so ``except Exception`` lets it through
    and it would end the node. Seen with tight tolerances on an LMI (``Eigval error`` in the PSD
    cone's step length); it is a solver failure like any other.
    """
    return type(exc).__name__ == "PanicException"


@dataclass(frozen=True)
class ParamSlot:
    """Where parameter ``name`` sits in ``theta`` (column-major, as cvxpy orders it)."""

    name: str
    col: int
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1


@dataclass(frozen=True)
class CompiledSolution:
    """One solve: cvxpy's status string, the named variables (``None`` without a solution)."""

    status: str
    values: dict[str, Any] | None
    objective: float
    solve_time: float
    iterations: int
    error: str = ""


class _Csc:
    """A CSC matrix as the lists Clarabel's Python binding reads (``data``, ``indices``, ``indptr``).

    Clarabel copies them into Rust vectors element by element, faster from Python lists than from
    numpy arrays (a large share of a problem's set-up, docs/performance.md), and
    no ``scipy.sparse`` object, with its format checks, is built per solve. The pattern must be
    canonical (sorted row indices, no duplicates), as every pattern here is.
    """

    __slots__ = ("shape", "indptr", "indices", "data")
    has_canonical_format = True

    def __init__(self, shape: tuple[int, int], indptr: list[int], indices: list[int], data: list[float]) -> None:
        self.shape, self.indptr, self.indices, self.data = shape, indptr, indices, data


class _RowMap:
    """``y = G v`` for a fixed sparse ``G``, one ``bincount`` instead of a ``scipy.sparse`` product.

    Built from one or more CSR matrices stacked by rows, so every Clarabel datum (or every
    variable) comes from one call, without a ``scipy.sparse`` product's format checks on every call. Each row is
    summed in the CSR's own entry order, from 0.0, as
    ``csr_matvec`` sums it: the bits are those of ``G @ v`` (a test checks it).
    """

    __slots__ = ("rows", "cols", "vals", "n_rows", "spans")

    def __init__(self, blocks: list[Any]) -> None:
        rows, cols, vals, spans, r0 = [], [], [], [], 0
        for G in blocks:
            G = sp.csr_matrix(G)
            m = G.shape[0]
            rows.append(r0 + np.repeat(np.arange(m), np.diff(G.indptr)))
            cols.append(G.indices)
            vals.append(G.data.astype(float))
            spans.append((r0, r0 + m))
            r0 += m
        self.rows = np.concatenate(rows).astype(np.intp)
        self.cols = np.concatenate(cols).astype(np.intp)
        self.vals = np.concatenate(vals)
        self.n_rows, self.spans = r0, tuple(spans)

    def __call__(self, v: np.ndarray) -> list[np.ndarray]:
        y = np.bincount(self.rows, weights=self.vals * v[self.cols], minlength=self.n_rows)
        return [y[a:b] for a, b in self.spans]


class _DropZeros:
    """CSC matrices of one pattern ``(idx, ptr)`` without their explicit zeros, as cvxpy passes them.

    cvxpy drops them, so Clarabel sees the same pattern (hence the same chordal decomposition and
    KKT ordering) on both paths. Which entries are zero depends on the data (e.g. a zero in a
    vertex matrix), so the reduced pattern is kept per zero mask: the same mask every step, so
    it is computed once. A pure function of the values either way.
    """

    __slots__ = ("idx", "ptr", "shape", "_by_mask")

    def __init__(self, idx: np.ndarray, ptr: np.ndarray, shape: tuple[int, int]) -> None:
        self.idx, self.ptr, self.shape = np.asarray(idx), np.asarray(ptr), shape
        self._by_mask: dict[bytes, tuple[np.ndarray | None, list[int], list[int]]] = {}

    def __call__(self, values: np.ndarray) -> _Csc:
        keep = values != 0.0
        key = keep.tobytes()
        hit = self._by_mask.get(key)
        if hit is None:
            if len(self._by_mask) >= 64:  # bounded: a pathological sequence of masks costs a recompute
                self._by_mask.clear()
            if keep.all():
                hit = (None, self.ptr.tolist(), self.idx.tolist())
            else:
                n_cols = self.shape[1]
                cols = np.repeat(np.arange(n_cols), np.diff(self.ptr))[keep]
                new_ptr = np.zeros(n_cols + 1, dtype=np.int64)
                np.cumsum(np.bincount(cols, minlength=n_cols), out=new_ptr[1:])
                hit = (keep, new_ptr.tolist(), self.idx[keep].tolist())
            self._by_mask[key] = hit
        mask, ptr, idx = hit
        return _Csc(self.shape, ptr, idx, (values if mask is None else values[mask]).tolist())


@dataclass(frozen=True, eq=False)
class CompiledProblem:
    """Clarabel's data as an affine function of the parameters; see the module docstring.

    ``data = G [theta; 1]`` for each of ``P`` (upper triangle, CSC pattern ``P_idx, P_ptr``),
    ``A`` (pattern ``A_idx, A_ptr``), ``q``, ``b`` and the objective offset ``d``; variable
    ``v`` is ``X_v x`` reshaped (column-major) to its shape.
    """

    params: tuple[ParamSlot, ...]
    variables: tuple[tuple[str, tuple[int, ...]], ...]
    n_x: int
    A_shape: tuple[int, int]
    cones: tuple[tuple[str, Any], ...]
    settings: tuple[tuple[str, Any], ...]
    arrays: Mapping[str, Any] = field(repr=False)
    key: str = ""

    def __post_init__(self) -> None:
        a = self.arrays
        object.__setattr__(self, "_slots", {p.name: p for p in self.params})
        object.__setattr__(self, "_n_theta", sum(p.size for p in self.params))
        object.__setattr__(self, "_slot_spans", tuple((p.name, p.col, p.col + p.size, p.shape) for p in self.params))
        object.__setattr__(self, "_G", {k: a[k] for k in ("GP", "GA", "Gq", "Gb", "Gd")})
        object.__setattr__(self, "_X", [(name, shape, a[f"X.{name}"]) for name, shape in self.variables])
        # The per-solve maps (bit-identical to the scipy.sparse products above, fewer calls).
        object.__setattr__(self, "_data_map", _RowMap([a[k] for k in ("GP", "GA", "Gq", "Gb", "Gd")]))
        object.__setattr__(self, "_x_map", _RowMap([X for _, _, X in self._X]))
        object.__setattr__(self, "_P_drop", _DropZeros(a["P_idx"], a["P_ptr"], (self.n_x, self.n_x)))
        object.__setattr__(self, "_A_drop", _DropZeros(a["A_idx"], a["A_ptr"], self.A_shape))
        # Built once: Clarabel copies both into the solver, and this runs every control step.
        object.__setattr__(self, "_settings", self.clarabel_settings())
        object.__setattr__(self, "_cones", self.solver_cones())
        # Clarabel's panics seen (here and upstream) are in the PSD cone: only those solves pay for the guard
        object.__setattr__(self, "_guarded", any(kind == "psd" for kind, _ in self.cones))

    # -- data ----------------------------------------------------------------------------
    def theta(self, values: Mapping[str, Any]) -> np.ndarray:
        """``[theta; 1]`` from one value per parameter name (every parameter is required)."""
        th = np.empty(self._n_theta + 1)
        for name, col, end, shape in self._slot_spans:  # runs every solve: no per-slot property calls
            v = values.get(name)
            if v is None:
                raise ValueError(f"CompiledProblem: parameter {name!r} has no value")
            if type(v) is not np.ndarray or v.dtype != np.float64:
                v = np.asarray(v, dtype=float)
            if v.shape != shape:
                raise ValueError(f"CompiledProblem: parameter {name!r} expects shape {shape}, got {v.shape}")
            th[col:end] = v.ravel(order="F") if v.ndim > 1 else v.ravel()
        th[-1] = 1.0
        return th

    def data(self, theta: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, float]:
        """Clarabel's ``(P, q, A, b)`` (``P`` upper triangle) and the offset ``d`` at ``[theta; 1]``."""
        a, G = self.arrays, self._G
        P = sp.csc_matrix((G["GP"] @ theta, a["P_idx"].copy(), a["P_ptr"].copy()), shape=(self.n_x, self.n_x))
        A = sp.csc_matrix((G["GA"] @ theta, a["A_idx"].copy(), a["A_ptr"].copy()), shape=self.A_shape)
        return P, G["Gq"] @ theta, A, G["Gb"] @ theta, float((G["Gd"] @ theta)[0])

    def clarabel_settings(self) -> clarabel.DefaultSettings:
        """Clarabel's defaults with :attr:`settings` applied, as cvxpy applies ``solver_opts``."""
        s = clarabel.DefaultSettings()
        s.verbose = False
        for name, value in self.settings:
            setattr(s, name, value)
        return s

    def solver_cones(self) -> list[Any]:
        return [_CONES[kind](arg) for kind, arg in self.cones]

    # -- solve ---------------------------------------------------------------------------
    def solve(self, values: Mapping[str, Any]) -> CompiledSolution:
        """Solve at the given parameter values; a pure function of them (no warm start)."""
        return self.solve_theta(self.theta(values))

    def solve_theta(self, theta: np.ndarray) -> CompiledSolution:
        vP, vA, q, b, vd = self._data_map(theta)
        if not finite_data(vP, vA, q, b):  # Clarabel would iterate on NaN (or panic): refused, a failed solve
            return CompiledSolution(SOLVER_ERROR, None, float("nan"), 0.0, 0, error=NONFINITE_DATA)
        P, A, d = self._P_drop(vP), self._A_drop(vA), float(vd[0])
        sol, error = self._clarabel(P, q, A, b, self._settings)
        if error.startswith("PanicException") and dict(self.settings).get("iterative_refinement_enable") is False:
            # The panic measured (an infeasible LMI: the PSD cone's eigen decomposition of an iterate made of
            # unrefined linear solves) does not happen with refinement on, which answers 'infeasible'.
            settings = self.clarabel_settings()
            settings.iterative_refinement_enable = True
            sol, again = self._clarabel(P, q, A, b, settings)
            error = f"{error}; " + (again if sol is None else "re-solved with iterative refinement")
        if sol is None:
            return CompiledSolution(SOLVER_ERROR, None, float("nan"), 0.0, 0, error=error)
        status = STATUS_MAP.get(str(sol.status), SOLVER_ERROR)
        values = None
        if status in SOLUTION_PRESENT:
            values = {}
            for (name, shape, _), v in zip(self._X, self._x_map(np.asarray(sol.x, dtype=float))):
                values[name] = v.reshape(shape, order="F").copy() if shape else float(v[0])
        objective = (
            float(sol.obj_val) + d
            if status in SOLUTION_PRESENT or status.startswith(("infeasible", "unbounded"))
            else float("nan")
        )
        return CompiledSolution(status, values, objective, float(sol.solve_time), int(sol.iterations), error=error)

    def _clarabel(self, P, q: np.ndarray, A, b: np.ndarray, settings) -> tuple[Any, str]:
        """``(Clarabel's solution, "")``, or ``(None, what went wrong)``: a panic (reported, :func:`report_panic`)
        or another exception are a failed solve, as cvxpy reports them."""
        try:
            with solver_guard() if self._guarded else contextlib.nullcontext():
                # q and b as lists too (_Csc): Clarabel copies a list's floats faster than a numpy array's
                return clarabel.DefaultSolver(P, q.tolist(), A, b.tolist(), self._cones, settings).solve(), ""
        except BaseException as exc:
            if is_solver_panic(exc):
                return None, report_panic(exc)
            if not isinstance(exc, Exception):
                raise  # KeyboardInterrupt, SystemExit
            return None, f"{type(exc).__name__}: {exc}"

    # -- persistence -----------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """An ``.npz`` image: the arrays plus a JSON header (no pickle)."""
        sparse = sorted(k for k, v in self.arrays.items() if sp.issparse(v))
        header = {
            "params": [[p.name, p.col, list(p.shape)] for p in self.params],
            "variables": [[n, list(s)] for n, s in self.variables],
            "n_x": self.n_x,
            "A_shape": list(self.A_shape),
            "cones": [list(c) for c in self.cones],
            "settings": [list(s) for s in self.settings],
            "key": self.key,
            "sparse": sparse,
        }
        out: dict[str, np.ndarray] = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)}
        for name, arr in self.arrays.items():
            if name in sparse:
                m = sp.csr_matrix(arr)
                out[f"{name}:data"], out[f"{name}:indices"], out[f"{name}:indptr"] = m.data, m.indices, m.indptr
                out[f"{name}:shape"] = np.array(m.shape)
            else:
                out[name] = np.asarray(arr)
        buf = io.BytesIO()
        np.savez(buf, **out)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> CompiledProblem:
        """Inverse of :meth:`to_bytes`."""
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            files = {k: z[k] for k in z.files}
        h = json.loads(files.pop("header").tobytes().decode())
        arrays: dict[str, Any] = {k: v for k, v in files.items() if ":" not in k}
        for name in h["sparse"]:
            arrays[name] = sp.csr_matrix(
                (files[f"{name}:data"], files[f"{name}:indices"], files[f"{name}:indptr"]),
                shape=tuple(int(s) for s in files[f"{name}:shape"]),
            )
        return cls(
            params=tuple(ParamSlot(n, int(c), tuple(s)) for n, c, s in h["params"]),
            variables=tuple((n, tuple(s)) for n, s in h["variables"]),
            n_x=int(h["n_x"]),
            A_shape=(int(h["A_shape"][0]), int(h["A_shape"][1])),
            cones=tuple((c[0], c[1]) for c in h["cones"]),
            settings=tuple((s[0], s[1]) for s in h["settings"]),
            arrays=arrays,
            key=h["key"],
        )


# ----------------------------------------------------------------------------------------------
# The recipe's parts are fixed for the life of a process: memoised, a key costs a hash of a few kB, not a read and
# a tokenise of the sources (that was most of a plug-and-play redesign's time, docs/results/pnp.md).
@functools.lru_cache(maxsize=None)
def _source_digest(module: str) -> str:
    """SHA-256 of a module's source file, found without importing it (so without cvxpy)."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return "unknown"
    with open(spec.origin, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@functools.lru_cache(maxsize=None)
def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "none"


@functools.lru_cache(maxsize=None)
def _builder_source(builder: Callable[..., Any]) -> str:
    return inspect.getsource(builder)


def problem_key(kind: str, structure: Mapping[str, Any], builder: Callable[..., Any]) -> str:
    """Content address of a compiled problem.

    Two problems get the same key only if they come from the same builder source with the same
    structure, compiled by the same compiler source with the same cvxpy and Clarabel, so a
    cached problem can never be stale.
    """
    recipe = {
        "kind": kind,
        "structure": dict(structure),
        "builder": _builder_source(builder),
        "compiler": _source_digest("rdlmpc.agents.fastsolve"),
        "this": _source_digest(__name__),
        "cvxpy": _version("cvxpy"),
        "clarabel": _version("clarabel"),
    }
    blob = json.dumps(recipe, sort_keys=True, default=repr).encode()
    return f"{kind}-{hashlib.sha256(blob).hexdigest()[:24]}"


class ProblemCache:
    """Compiled problems by key, compiled on first use and shared after that.

    Subclasses may persist them (:meth:`load` / :meth:`store`); this one keeps them in memory.
    """

    def __init__(self) -> None:
        self._mem: dict[str, CompiledProblem] = {}
        self.compiled = 0  #: how many problems this cache had to compile (the rest were found)

    def get(self, key: str, build: Callable[[], CompiledProblem]) -> CompiledProblem:
        cp_ = self._mem.get(key)
        if cp_ is None:
            cp_ = self.load(key)
            if cp_ is None:
                with self.exclusive(key):
                    # another process may have compiled it while this one waited: compile once per machine
                    cp_ = self.load(key)
                    if cp_ is None:
                        cp_ = build()
                        self.compiled += 1
                        self.store(key, cp_)
            self._mem[key] = cp_
        return cp_

    def exclusive(self, key: str) -> contextlib.AbstractContextManager:  # noqa: ARG002  (persistence hook)
        """Held while ``key`` is compiled; a persisted cache makes other processes wait for it."""
        return contextlib.nullcontext()

    def load(self, key: str) -> CompiledProblem | None:  # noqa: ARG002  (persistence hook)
        return None

    def store(self, key: str, problem: CompiledProblem) -> None:  # noqa: ARG002  (persistence hook)
        return None


@dataclass(frozen=True)
class Solved:
    """What a :class:`ParametricSolver` solve gives: cvxpy's status, the variables, Clarabel's time."""

    status: str
    failed: bool
    solve_time: float
    values: dict[str, Any] | None


__all__ = [
    "CompiledProblem",
    "CompiledSolution",
    "ParamSlot",
    "ProblemCache",
    "SOLVER_SETTINGS",
    "STATUS_MAP",
    "Solved",
    "is_solver_panic",
    "problem_key",
]
