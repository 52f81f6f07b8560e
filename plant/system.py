"""Any set of coupled subsystems with polytopic uncertainty: the one description every method uses.

Agent ``i`` (paper eq. 1-6, in general form)::

    x_i(k+1) = A_ii^l x_i + B_i^l u_i + sum_{j in N(i)} A_ij^l x_j,      y_i = C_i x_i

with ``l`` one of agent ``i``'s ``L_i >= 1`` polytope vertices: the true matrices at any time
are a convex combination ``sum_l lambda_il(t) [A_ii^l B_i^l A_ij^l]`` of them. ``j`` is an
(in-)neighbour of ``i`` when a coupling ``j -> i`` exists (``A_ij != 0``); the graph is directed,
so a platoon's follower may hear its predecessor and not the other way round. A coupling
gives one ``A_ij`` for every vertex of the receiving agent, or one per vertex.

The system is given in **discrete** time (the matrices at the run's sample time ``Ts``) or
in **continuous** time, discretised exactly by zero-order hold at ``Ts``
(:func:`~rdlmpc.plant.discrete.discretise`). In continuous time each agent's model holds its neighbours' states
over a sample like inputs (:func:`~rdlmpc.plant.hull.held_input_error` measures what that ignores), and the
vertices of the discretised model only approximate the discretised polytope
(:func:`~rdlmpc.plant.hull.hull_error`); the true plant integrates the continuous dynamics exactly.

Each agent also carries its cost weights ``M_i`` (PSD) and ``R_i`` (PD) of eq. 14, its
optional Lasso weight ``S_i`` (eq. 12), its box input bound ``|u_i[h]| <= u_max_i[h]``, its
initial state, and optionally its own noise covariances and uncertainty signal (otherwise
the run's ``[noise]`` and ``[uncertainty]`` apply). Every method, node and report takes the
system from here: message shapes, the cost ``J`` and the certificates all follow it.

Pure code: numpy and scipy only.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from .validate import Array, ConfigError, as_covariance, as_matrix, as_vector, check_keys, frozen

TIME_DOMAINS = ("discrete", "continuous")
#: Agent names become labels in reports and node names: the alphabet of run ids.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
#: A unit as the user writes it (``"rad/s"``, ``"N m"``, ``"m/s^2"``): up to 32 printable characters
#: but ``,`` ``[`` ``]`` ``"`` (it goes into CSV headers and axis labels as ``name [unit]``). The
#: empty string: not declared (shown as such; nothing is guessed from a name).
UNIT_PATTERN = re.compile(r'[^\x00-\x1f\x7f,\[\]"]{0,32}')
#: What a figure or an export says for a unit the system file does not declare.
UNDECLARED_UNIT = "unit not declared"


def as_units(where: str, value: Any, count: int) -> tuple[str, ...]:
    """``count`` units: one string for every entry of that kind, or a list of ``count`` strings."""
    units = (value,) * count if isinstance(value, str) else value
    if not isinstance(units, (list, tuple)) or len(units) != count or not all(isinstance(u, str) for u in units):
        shown = list(value) if isinstance(value, tuple) else value
        raise ConfigError(f"{where}: expected one unit string or a list of {count}, got {shown!r}")
    for u in units:
        if not UNIT_PATTERN.fullmatch(u):
            raise ConfigError(f'{where}: {u!r} is not a unit (up to 32 printable characters, none of , [ ] ")')
    return tuple(units)


def stage_cost(x: Array, u: Array, M: Array, R: Array) -> Array:
    """The stage cost ``x' M x + u' R u`` of eq. 14 (without the l1 term): the one definition.

    ``x`` ``(..., n)`` and ``u`` ``(..., m)``; leading axes are kept (``(T, n)`` and ``(T, m)``
    give ``(T,)``). With an agent's ``M_i``, ``R_i`` it is that agent's; the run's cost is
    :meth:`System.stage_costs`, every agent's with the system's weights.
    """
    return np.einsum("...i,ij,...j->...", x, M, x) + np.einsum("...i,ij,...j->...", u, R, u)


def _check_present(where: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{where}.present: expected true or false, got {value!r}")


def _vertex_list(
    where: str, value: Any, shape: tuple[int | None, int | None], count: int | None = None
) -> tuple[Array, ...]:
    """One matrix (for every vertex) or a list of matrices (one per vertex)."""
    if isinstance(value, np.ndarray):
        value = value.tolist() if value.ndim == 2 else list(value)
    if (
        isinstance(value, (list, tuple))
        and value
        and isinstance(value[0], (list, tuple, np.ndarray))
        and len(value[0])
        and isinstance(value[0][0], (list, tuple, np.ndarray))
    ):
        mats = tuple(as_matrix(f"{where}[{l}]", v, shape) for l, v in enumerate(value))
        if count is not None and len(mats) not in (1, count):
            raise ConfigError(f"{where}: expected one matrix or {count} (one per vertex), got {len(mats)}")
        shapes = {m.shape for m in mats}
        if len(shapes) > 1:
            raise ConfigError(f"{where}: every vertex's matrix must have the same shape, got {sorted(shapes)}")
        return mats
    return (as_matrix(where, value, shape),)


# -- the description ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Agent:
    """One subsystem: its polytope, output, cost weights, bounds and initial state.

    Parameters
    ----------
    name : str
        Label (1-64 characters from ``[A-Za-z0-9_-]``), unique in the system.
    A : matrix or sequence of matrices
        ``A_ii`` at each of the agent's ``L >= 1`` vertices, ``(n_x, n_x)``.
    B : matrix or sequence of matrices
        ``B_i``: one ``(n_x, n_u)`` matrix for every vertex, or one per vertex.
    u_max : sequence of float
        Box bound ``|u[h]| <= u_max[h]``, ``> 0`` (a scalar is broadcast).
    x0 : sequence of float
        Initial state, ``(n_x,)``.
    C : matrix, optional
        ``(n_y, n_x)``, rows linearly independent (eq. 34 inverts ``C C'``); default ``I``.
    M, R : matrix, optional
        State weight (PSD, ``(n_x, n_x)``) and input weight (PD, ``(n_u, n_u)``) of eq. 14; a
        scalar means that times ``I``. Default ``I``.
    S : matrix, optional
        Lasso weight of eq. 12, ``(q, n_u)``; None: the method's own (``rd_lmpc.S``).
    process_noise, measurement_noise : matrix, optional
        Covariances of ``w_i`` ``(n_x, n_x)`` and ``v_i`` ``(n_y, n_y)``; None: the run's ``[noise]``.
    uncertainty : UncertaintySpec, optional
        This agent's ``lambda_i(t)``; None: the run's ``[uncertainty]``.
    state_names, input_names : sequence of str, optional
        Labels for plots and exports (default ``x1, x2, ...`` and ``u1, ...``).
    state_units : str or sequence of str, optional
        The unit of each state as written (``"rad/s"``, ``"N m"``): one string for every state, or
        one per state. Figures, exports, views and the Foxglove layout show it; nothing is inferred
        from a name. Default: not declared (``""``).
    input_units : str or sequence of str, optional
        The unit of each input: one string for every input, or one per input. Default: not declared.
    output_units : str or sequence of str, optional
        The unit of each output ``y = C x``: one string for every output, or one per output.
        Default: the state units when ``C`` is left out (``y = x``), else not declared.
    present : bool, optional
        In the system at the start of a run (default); false: it joins later, by a ``[[event]]`` of the
        run or a request (plug and play, :mod:`~rdlmpc.plant.topology`).
    """

    name: str
    A: tuple[Array, ...]
    B: tuple[Array, ...]
    u_max: Array
    x0: Array
    C: Array | None = None
    M: Array | float | None = None
    R: Array | float | None = None
    S: Array | None = None
    process_noise: Array | float | None = None
    measurement_noise: Array | float | None = None
    uncertainty: Any = None
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] | str = ""
    input_units: tuple[str, ...] | str = ""
    output_units: tuple[str, ...] | str | None = None
    present: bool = True

    def __post_init__(self) -> None:
        where = f"agent[{self.name!r}]" if isinstance(self.name, str) else "agent"
        _check_present(where, self.present)
        if not isinstance(self.name, str) or not NAME_PATTERN.fullmatch(self.name):
            raise ConfigError(f"{where}.name: expected 1-64 characters from [A-Za-z0-9_-], got {self.name!r}")
        A = _vertex_list(f"{where}.A", self.A, (None, None))
        n = A[0].shape[0]
        if A[0].shape != (n, n):
            raise ConfigError(f"{where}.A: expected a square matrix, got shape {A[0].shape}")
        L = len(A)
        B = _vertex_list(f"{where}.B", self.B, (n, None), count=L)
        m = B[0].shape[1]
        if m < 1:
            raise ConfigError(f"{where}.B: needs at least one input column")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("A", A)
        set_("B", B if len(B) == L else B * L)
        set_("u_max", as_vector(f"{where}.u_max", self.u_max, m))
        if not np.all(self.u_max > 0):
            raise ConfigError(f"{where}.u_max: input bounds must be > 0, got {self.u_max.tolist()}")
        set_("x0", as_vector(f"{where}.x0", self.x0, n))
        identity_output = self.C is None
        C = np.eye(n) if self.C is None else as_matrix(f"{where}.C", self.C, (None, n))
        if C.shape[0] < 1:
            raise ConfigError(f"{where}.C: needs at least one output row")
        if np.linalg.matrix_rank(C) < C.shape[0]:
            raise ConfigError(f"{where}.C: rows must be linearly independent (eq. 34 inverts C C')")
        set_("C", frozen(C))
        set_("M", as_covariance(f"{where}.M", 1.0 if self.M is None else self.M, n))
        set_("R", as_covariance(f"{where}.R", 1.0 if self.R is None else self.R, m, definite=True))
        if self.S is not None:
            S = as_matrix(f"{where}.S", self.S, (None, m))
            set_("S", S)
        for key, size in (("process_noise", n), ("measurement_noise", C.shape[0])):
            v = getattr(self, key)
            if v is not None:
                set_(key, as_covariance(f"{where}.{key}", v, size))
        for key, count, stem in (("state_names", n, "x"), ("input_names", m, "u")):
            names = tuple(getattr(self, key)) or tuple(f"{stem}{h + 1}" for h in range(count))
            if len(names) != count or not all(isinstance(s, str) for s in names):
                raise ConfigError(f"{where}.{key}: expected {count} strings, got {list(names)!r}")
            set_(key, names)
        set_("state_units", as_units(f"{where}.state_units", self.state_units, n))
        set_("input_units", as_units(f"{where}.input_units", self.input_units, m))
        out = self.output_units
        if out is None:
            out = self.state_units if identity_output else ""
        set_("output_units", as_units(f"{where}.output_units", out, C.shape[0]))

    def __eq__(self, other: object) -> bool:  # the matrices: numpy's == is elementwise
        if not isinstance(other, Agent):
            return NotImplemented
        return System(agents=(self,)).to_dict() == System(agents=(other,)).to_dict()

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    @property
    def n_x(self) -> int:
        return self.A[0].shape[0]

    @property
    def n_u(self) -> int:
        return self.B[0].shape[1]

    @property
    def n_y(self) -> int:
        assert self.C is not None
        return self.C.shape[0]

    @property
    def n_vertices(self) -> int:
        return len(self.A)


@dataclass(frozen=True, eq=False)
class Coupling:
    """``x_to(k+1) += A x_from(k)``: agent ``src`` is an (in-)neighbour of ``dst``.

    ``A`` is one ``(n_x[dst], n_x[src])`` matrix for every vertex of ``dst``, or one per vertex.

    Parameters
    ----------
    src : str
        The neighbour whose state enters (``from`` in a file).
    dst : str
        The agent whose dynamics it enters (``to`` in a file).
    A : matrix or sequence of matrices
        ``A_ij``: one ``(n_x[dst], n_x[src])`` matrix for every vertex of ``dst``, or one per vertex.
    present : bool, optional
        In force at the start when both its agents are (default); false: only once one of its agents
        (re)joins (plug and play, :mod:`~rdlmpc.plant.topology`).
    """

    src: str
    dst: str
    A: tuple[Array, ...]
    present: bool = True

    def __post_init__(self) -> None:
        _check_present(f"coupling[{self.src!r} -> {self.dst!r}]", self.present)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Coupling):
            return NotImplemented
        return (self.src, self.dst, len(self.A)) == (other.src, other.dst, len(other.A)) and all(
            np.array_equal(a, b) for a, b in zip(self.A, other.A)
        )

    __hash__ = None  # type: ignore[assignment]


def _stacked(size: str) -> tuple[cached_property, property]:
    """For a :class:`System`: the slices of every agent's ``size`` (``n_x``, ``n_u``, ...) in the
    stacked vector, computed once, and the stacked vector's length."""

    def slices(self: "System") -> tuple[slice, ...]:
        out, at = [], 0
        for a in self.agents:
            out.append(slice(at, at + getattr(a, size)))
            at += getattr(a, size)
        return tuple(out)

    def total(self: "System") -> int:
        return sum(getattr(a, size) for a in self.agents)

    return cached_property(slices), property(total)


@dataclass(frozen=True, eq=False)
class System:
    """Agents, directed couplings and the time domain; validated on construction.

    Parameters
    ----------
    agents : sequence of Agent
        At least one. Agent ``i`` is the ``i``-th (its link index in keys and messages).
    couplings : sequence of Coupling
        Directed edges; at most one per ordered pair, no self-loops.
    time : str
        ``discrete`` (matrices at the run's ``Ts``) or ``continuous`` (exact ZOH at ``Ts``).
    name : str
        What generated it (``chain``, ``platoon``, ...) or ``system`` for a file; for reports.
    """

    agents: tuple[Agent, ...]
    couplings: tuple[Coupling, ...] = ()
    time: str = "discrete"
    name: str = "system"

    def __post_init__(self) -> None:
        agents = tuple(self.agents)
        if not agents:
            raise ConfigError("agent: a system needs at least one [[agent]]")
        for a in agents:
            if not isinstance(a, Agent):
                raise ConfigError(f"agent: expected Agent, got {type(a).__name__}")
        names = [a.name for a in agents]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"agent.name: {dup[0]!r} is given to more than one agent")
        if self.time not in TIME_DOMAINS:
            raise ConfigError(f"system.time: expected one of {list(TIME_DOMAINS)}, got {self.time!r}")
        index = {n: i for i, n in enumerate(names)}
        seen: set[tuple[int, int]] = set()
        couplings = []
        for e, c in enumerate(self.couplings):
            where = f"coupling[{e}]"
            for key in ("src", "dst"):
                v = getattr(c, key)
                if v not in index:
                    label = "from" if key == "src" else "to"
                    raise ConfigError(f"{where}.{label}: no agent named {v!r} (agents: {', '.join(names)})")
            s, d = index[c.src], index[c.dst]
            if s == d:
                raise ConfigError(f"{where}: a coupling from {c.src!r} to itself belongs in that agent's A")
            if (s, d) in seen:
                raise ConfigError(f"{where}: a second coupling from {c.src!r} to {c.dst!r}")
            seen.add((s, d))
            A = _vertex_list(f"{where}.A", c.A, (agents[d].n_x, agents[s].n_x), count=agents[d].n_vertices)
            couplings.append(Coupling(src=c.src, dst=c.dst, A=A, present=c.present))
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "couplings", tuple(couplings))

    def __eq__(self, other: object) -> bool:
        """Equal when the file forms are (every matrix bit for bit, names, graph, time domain)."""
        if not isinstance(other, System):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    # -- structure --------------------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @cached_property
    def index(self) -> dict[str, int]:
        return {a.name: i for i, a in enumerate(self.agents)}

    @cached_property
    def _in_edges(self) -> tuple[tuple[tuple[int, tuple[Array, ...]], ...], ...]:
        edges: list[list[tuple[int, tuple[Array, ...]]]] = [[] for _ in self.agents]
        for c in self.couplings:
            edges[self.index[c.dst]].append((self.index[c.src], c.A))
        return tuple(tuple(sorted(e, key=lambda t: t[0])) for e in edges)

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Agents whose state enters agent ``i``'s dynamics (sources of couplings into ``i``), ascending."""
        return tuple(j for j, _ in self._in_edges[i])

    def coupling(self, i: int, j: int, l: int = 0) -> Array:
        """``A_ij`` at vertex ``l`` of agent ``i`` (zeros if ``j`` is not a neighbour of ``i``)."""
        for src, mats in self._in_edges[i]:
            if src == j:
                return mats[l] if len(mats) > 1 else mats[0]
        return np.zeros((self.agents[i].n_x, self.agents[j].n_x))

    # Where each agent's entries stand in the stacked vectors, and their lengths, per agent dimension.
    state_slices, n_states = _stacked("n_x")
    input_slices, n_inputs = _stacked("n_u")
    output_slices, n_outputs = _stacked("n_y")
    weight_slices, n_weights = _stacked("n_vertices")

    @property
    def n_whole_vertices(self) -> int:
        """Vertices of the whole system's polytope: the product of the agents' counts."""
        return math.prod(a.n_vertices for a in self.agents)

    def x0_vector(self) -> Array:
        return np.concatenate([a.x0 for a in self.agents])

    def u_max_vector(self) -> Array:
        return np.concatenate([a.u_max for a in self.agents])

    def output_matrix(self) -> Array:
        """Whole-system ``C = blockdiag(C_i)``."""
        return _blockdiag([a.C for a in self.agents])

    def weights(self) -> tuple[Array, Array]:
        """Whole-system ``(blockdiag(M_i), blockdiag(R_i))``."""
        return _blockdiag([a.M for a in self.agents]), _blockdiag([a.R for a in self.agents])

    # -- the cost of eq. 14 (without the l1 term), one definition ------------------------------
    def stage_costs(self, x: Array, u: Array) -> Array:
        """Per agent ``x_i' M_i x_i + u_i' R_i u_i``; ``x`` ``(..., n_states)``, ``u`` ``(..., n_inputs)``.

        Leading axes are kept: ``(T, n_states)`` and ``(T, n_inputs)`` give ``(T, N)``.
        """
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        return np.stack(
            [
                stage_cost(x[..., sx], u[..., su], a.M, a.R)
                for a, sx, su in zip(self.agents, self.state_slices, self.input_slices)
            ],
            axis=-1,
        )

    def stage_cost(self, x: Array, u: Array) -> float:
        """``sum_i x_i' M_i x_i + u_i' R_i u_i`` at one tick."""
        return float(self.stage_costs(x, u).sum())

    # -- continuous / discrete matrices of the whole system -----------------------------------
    def whole(self, vertex: tuple[int, ...] | None = None, weights: Array | None = None) -> tuple[Array, Array]:
        """Whole-system ``(A, B)`` in the system's own time domain.

        At one vertex per agent (``vertex[i]`` in ``range(L_i)``), at convex ``weights``
        (flattened per agent, :attr:`weight_slices`), or at the polytope's centre (neither).
        """
        n, m = self.n_states, self.n_inputs
        A = np.zeros((n, n))
        B = np.zeros((n, m))
        for i, a in enumerate(self.agents):
            lam = self._lam(i, vertex, weights)
            si = self.state_slices[i]
            A[si, si] = _combine(a.A, lam)
            B[si, self.input_slices[i]] = _combine(a.B, lam)
            for j, mats in self._in_edges[i]:
                A[si, self.state_slices[j]] = _combine(mats, lam) if len(mats) > 1 else mats[0]
        return A, B

    def _lam(self, i: int, vertex: tuple[int, ...] | None, weights: Array | None) -> Array:
        L = self.agents[i].n_vertices
        if vertex is not None:
            lam = np.zeros(L)
            lam[vertex[i]] = 1.0
            return lam
        if weights is not None:
            return np.asarray(weights, dtype=float)[self.weight_slices[i]]
        return np.full(L, 1.0 / L)

    def agent_matrices(self, i: int, lam: Array | None = None) -> tuple[Array, Array, Array]:
        """Agent ``i``'s ``(A_ii, B_i, [A_ij ...])`` at weights ``lam`` (default: the centre), own time domain."""
        a = self.agents[i]
        lam = np.full(a.n_vertices, 1.0 / a.n_vertices) if lam is None else np.asarray(lam, dtype=float)
        D = [(_combine(m, lam) if len(m) > 1 else m[0]) for _, m in self._in_edges[i]]
        Dm = np.hstack(D) if D else np.zeros((a.n_x, 0))
        return _combine(a.A, lam), _combine(a.B, lam), Dm

    # -- files ------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], *, name: str = "system") -> "System":
        """From the parsed TOML tables ``{"system": {...}, "agent": [...], "coupling": [...]}``."""
        return system_from_tables(data, name=name)

    @classmethod
    def from_toml(cls, path: str) -> "System":
        """Read the ``[system]``, ``[[agent]]`` and ``[[coupling]]`` tables of a TOML file.

        Other tables of the file (``[run]``, the method tables) are ignored here; the run
        configuration (:func:`rdlmpc.protocol.config.load`) reads the whole file.
        """
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"system: no such file: {path}") from None
        except IsADirectoryError:
            raise ConfigError(f"system: {path} is a directory, not a TOML file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"system: {path} is not valid TOML: {exc}") from None
        if "system" not in data and "agent" not in data:
            raise ConfigError(f"system: {path} has no [system] table and no [[agent]]")
        return system_from_tables({k: data[k] for k in ("system", "agent", "coupling") if k in data})

    def to_dict(self) -> dict[str, Any]:
        """The file form (:meth:`from_dict` turns it back into an equal system); TOML/JSON-safe."""
        agents = []
        for a in self.agents:
            d: dict[str, Any] = {"name": a.name, "A": [m.tolist() for m in a.A]}
            d["B"] = a.B[0].tolist() if all(np.array_equal(b, a.B[0]) for b in a.B) else [b.tolist() for b in a.B]
            d.update(C=a.C.tolist(), M=a.M.tolist(), R=a.R.tolist(), u_max=a.u_max.tolist(), x0=a.x0.tolist())
            for key in ("S", "process_noise", "measurement_noise"):
                v = getattr(a, key)
                if v is not None:
                    d[key] = v.tolist()
            if a.uncertainty is not None:
                d["uncertainty"] = a.uncertainty.as_config()
            d["state_names"], d["input_names"] = list(a.state_names), list(a.input_names)
            for key in UNIT_KEYS:
                d[key] = list(getattr(a, key))
            if not a.present:  # written only when not the default: the files of fixed systems are unchanged
                d["present"] = False
            agents.append(d)
        couplings = [
            {
                "from": c.src,
                "to": c.dst,
                "A": c.A[0].tolist() if len(c.A) == 1 else [m.tolist() for m in c.A],
                **({} if c.present else {"present": False}),
            }
            for c in self.couplings
        ]
        out: dict[str, Any] = {"system": {"time": self.time, "name": self.name}, "agent": agents}
        if couplings:
            out["coupling"] = couplings
        return out


def _combine(mats: tuple[Array, ...], lam: Array) -> Array:
    """``sum_l lam_l mats[l]``; one matrix when there is one vertex (no arithmetic: exact)."""
    if len(mats) == 1:
        return np.array(mats[0])
    out = lam[0] * mats[0]
    for l in range(1, len(mats)):
        out = out + lam[l] * mats[l]
    return out


def _blockdiag(mats: list[Array]) -> Array:
    r = sum(m.shape[0] for m in mats)
    c = sum(m.shape[1] for m in mats)
    out = np.zeros((r, c))
    i = j = 0
    for m in mats:
        out[i : i + m.shape[0], j : j + m.shape[1]] = m
        i, j = i + m.shape[0], j + m.shape[1]
    return out


_AGENT_KEYS = (
    "name",
    "A",
    "B",
    "C",
    "M",
    "R",
    "S",
    "u_max",
    "x0",
    "process_noise",
    "measurement_noise",
    "uncertainty",
    "state_names",
    "input_names",
    "state_units",
    "input_units",
    "output_units",
    "present",
)
#: The keys of an agent's units (:func:`as_units`), in the file as on :class:`Agent`.
UNIT_KEYS = ("state_units", "input_units", "output_units")
_COUPLING_KEYS = ("from", "to", "A", "present")
_SYSTEM_KEYS = ("time", "name")


def system_from_tables(data: dict[str, Any], *, name: str = "system") -> System:
    """Validate ``{"system": {...}, "agent": [...], "coupling": [...]}`` (the file form) into a System."""
    from .uncertainty import UncertaintySpec  # the signal module imports this one

    sysd = check_keys("system", data.get("system", {}), _SYSTEM_KEYS)
    agents_d = data.get("agent")
    if not isinstance(agents_d, list) or not agents_d:
        raise ConfigError("agent: a system needs at least one [[agent]] table")
    agents = []
    for i, ad in enumerate(agents_d):
        ad = check_keys(f"agent[{i}]", ad, _AGENT_KEYS, ("name", "A", "B", "u_max", "x0"))
        kw = dict(ad)
        if "uncertainty" in kw:
            kw["uncertainty"] = UncertaintySpec.from_table(f"agent[{ad['name']!r}].uncertainty", kw["uncertainty"])
        for key in ("state_names", "input_names"):
            if key in kw:
                if not isinstance(kw[key], list):
                    raise ConfigError(f"agent[{ad['name']!r}].{key}: expected a list of strings")
                kw[key] = tuple(kw[key])
        agents.append(Agent(**kw))
    couplings = []
    cl = data.get("coupling", [])
    if not isinstance(cl, list):
        raise ConfigError("coupling: expected an array of [[coupling]] tables")
    for e, cd in enumerate(cl):
        cd = check_keys(f"coupling[{e}]", cd, _COUPLING_KEYS, ("from", "to", "A"))
        couplings.append(Coupling(src=cd["from"], dst=cd["to"], A=cd["A"], present=cd.get("present", True)))
    return System(
        agents=tuple(agents), couplings=tuple(couplings), time=sysd.get("time", "discrete"), name=sysd.get("name", name)
    )


__all__ = [
    "Agent",
    "Coupling",
    "System",
    "TIME_DOMAINS",
    "UNDECLARED_UNIT",
    "UNIT_KEYS",
    "UNIT_PATTERN",
    "as_units",
    "stage_cost",
    "system_from_tables",
]
