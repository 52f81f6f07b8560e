"""Random physical interconnected systems with polytopic uncertainty: one seed, one :class:`System`.

For hypothesis tests and for ``benchmarks/any_system.py``, which judges the controllers on systems
nobody tuned them for. Every draw is a system of masses, springs and dampers (SI units: kg, N/m,
N s/m, N, m, s), built in continuous time and, with probability ``spec.p_discrete``, handed over in
discrete time (each vertex's exact ZOH at ``spec.Ts``, :func:`~rdlmpc.plant.discrete.discretise`).

**An agent** is a chain of ``d`` masses (``dof``, ``1..3``), state ``[p_1..p_d, v_1..v_d, f...]``::

    M v' = -K p - C v + G diag(g) u_direct + (forces of the lagged actuators) + (couplings)
    f_h' = (g_h u_h - f_h) / tau_h          an input with a first-order actuator lag

``K`` and ``C``: a spring and a damper from each mass to the ground and between consecutive masses
(``k_internal > 0``, so mass 1 drives the whole chain). With probability ``p_unstable`` mass 1's
ground spring is negative (an inverted pendulum's ``-m g / l``, or a magnetic levitator's negative
stiffness), by ``k_negative`` beyond what the agent's other springs can hold: an open-loop unstable
mode at the polytope's centre (``_unstable``). Input 1 pushes mass 1 (so the chain is reachable from it);
each further input (``m`` up to ``min(inputs[1], d + 1)``: a redundant actuator when ``m > d``) pushes a
mass of its own while there is one, then a random mass. Each input's gain ``g_h``; with probability
``p_lag`` it acts through a lag ``tau_h`` (one more state).

**The graph** (``graphs``): ``chain``, ``ring`` (a cycle, ``N >= 3``), ``star`` (agent 0 the hub),
``erdos-renyi`` (each pair with probability ``p_edge``, redrawn until connected), all undirected
(a physical spring-damper between a random mass of each, felt by both), or ``predecessor`` (agent
``i`` hears agent ``i - 1``) and ``directed-ring`` (``i - 1 -> i`` mod ``N``): one-way, the follower
alone feels a virtual spring-damper to its predecessor (a spacing loop, as in a platoon).

**Sensors** (``sensors``): ``position`` (every mass's position), ``full`` (``C = I``) or ``random`` (a
Gaussian ``n_y x n_x`` matrix, ``n_y`` in ``1..n_x``, full row rank).

**Uncertainty.** Each agent draws ``L`` in ``vertices`` (``2..4``) and a set ``U`` of uncertain
parameters among ``mass``, ``stiffness``, ``damping``, ``gain``, ``coupling`` (the stiffness and damping of
the springs into this agent), with ``2^|U| >= L``; each one's relative spread ``delta`` in
``uncertainty``. Vertex ``l`` scales parameter ``p in U`` by ``1 + s_pl delta_p`` with signs ``s`` in
``{-1, +1}``: every row of ``s`` has both signs and its columns are distinct, so every uncertain
parameter takes both extremes and no two vertices are equal. Only parameters that enter the agent
are drawn (``coupling`` needs a coupling into it, ``stiffness`` a spring, ``damping`` a damper); an agent
with none of ``uncertain`` in it has one vertex, and ``L`` is at most ``2^(what enters)``. The true plant moves in
the convex hull
of the vertices' matrices (``plant/system.py``); with ``L < 2^|U|`` that hull is the polytope (a
simplex of corners of the parameter box, not the box). Coupling matrices are per vertex of the
receiving agent (its mass and its view of the coupling's stiffness).

**Bounds, start and weights.** ``x0``: each position uniform in ``+-[x0_position]`` (random sign), each
velocity in ``+-x0_velocity``, lag states 0. ``u_max``: ``u_margin`` (drawn) times the force that holds
``x0`` against the agent's own springs at their stiffest vertex, at its weakest gain (least squares
over the inputs, neighbours at rest), plus the force that would move the heaviest mass over the
largest ``|p0|`` in ``move_time`` seconds at constant acceleration (``2 m |p0| / T^2``), per unit gain.
``M = diag(position weights, velocity weights, lag weight)``, ``R_h = rho_h / u_max_h^2`` (``rho_h``
the cost of the full input, relative to a unit position error).

**Stabilisable and detectable.** By construction for generic parameters: input 1 on the end of a
chain of nonzero springs reaches every mass, a lag adds a stable pole in series, positions (or a
Gaussian ``C``) see every mass. Not a proof for every draw: :func:`draw` takes an ``accept`` test and
redraws (a fresh stream) until it passes, counting the redraws.

**Streams.** ``SeedSequence(seed, attempt)`` spawns one independent stream per aspect (size and graph,
each agent's physics, uncertainty, sensors, start, weights), so changing e.g. ``sensors`` leaves every
mass, spring and vertex of the same seed as it was.

Pure code: numpy only (besides :mod:`.system`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from .discrete import discretise
from .system import Agent, Coupling, System
from .validate import Array, ConfigError, integer

GRAPHS = ("chain", "ring", "star", "erdos-renyi", "predecessor", "directed-ring")
DIRECTED = ("predecessor", "directed-ring")
SENSORS = ("position", "full", "random")
UNCERTAIN = ("mass", "stiffness", "damping", "gain", "coupling")
#: Redraws of an Erdos-Renyi graph before giving up on connecting it (at p_edge >= 0.2 and N <= 12 the
#: chance of ever needing this many is negligible; a spec that does raises).
ER_ATTEMPTS = 200
#: Draws of a whole system :func:`draw` makes before it says the spec cannot pass ``accept``.
MAX_ATTEMPTS = 50
#: The streams of one attempt, in spawn order (adding one at the end keeps the others' draws).
STREAMS = ("size", "physics", "uncertainty", "sensors", "start", "weights")


def _range(where: str, v: Any, lo: float, hi: float | None = None, *, integer: bool = False) -> tuple:
    """A ``(low, high)`` pair with ``lo <= low <= high (<= hi)``."""
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(f"{where}: expected [low, high], got {v!r}")
    kind = int if integer else (int, float)
    if any(isinstance(x, bool) or not isinstance(x, kind) or not math.isfinite(x) for x in v):
        raise ConfigError(f"{where}: expected two {'integers' if integer else 'finite numbers'}, got {list(v)!r}")
    if not lo <= v[0] <= v[1] or (hi is not None and v[1] > hi):
        bound = f"{lo} <= low <= high" + (f" <= {hi}" if hi is not None else "")
        raise ConfigError(f"{where}: expected {bound}, got {list(v)!r}")
    return (v[0], v[1]) if integer else (float(v[0]), float(v[1]))


def _probability(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
        raise ConfigError(f"{where}: expected a probability in [0, 1], got {v!r}")
    return float(v)


def _choices(where: str, v: Any, known: tuple[str, ...]) -> tuple[str, ...]:
    if isinstance(v, str):
        v = (v,)
    if not isinstance(v, (list, tuple)) or not v or any(x not in known for x in v):
        raise ConfigError(f"{where}: expected a non-empty list from {list(known)}, got {v!r}")
    return tuple(v)


@dataclass(frozen=True)
class RandomSpec:
    """The distributions of :func:`random_system`: every range ``[low, high]``, inclusive; units SI.

    A pair of numbers is drawn uniformly, except ``mass`` and ``rho`` (log-uniform: a scale) and the
    integer pairs (uniform over the integers). A list of names is drawn uniformly from.

    Parameters
    ----------
    agents : [int, int]
        Number of agents ``N`` [-]. Default ``[2, 4]``.
    graphs : list of str
        Graph kinds (module docstring): from ``chain``, ``ring``, ``star``, ``erdos-renyi``,
        ``predecessor``, ``directed-ring``; with ``N < 3`` drawn from the others (a ring needs 3 agents; if
        only rings are allowed, a ring of 2 is a chain and a directed one ``predecessor``).
    p_edge : float
        ``erdos-renyi``: probability of each undirected edge [-]. Default 0.5.
    dof : [int, int]
        Masses per agent [-], ``1..3`` (each adds 2 states). Default ``[1, 3]``.
    inputs : [int, int]
        Inputs per agent ``m`` [-], ``1..3``, at most ``dof + 1``. Default ``[1, 3]``.
    p_lag : float
        Probability that an input acts through a first-order actuator lag [-]. Default 0.3.
    p_unstable : float
        Probability that an agent's first mass has a negative ground spring [-]. Default 0.3.
    mass : [float, float]
        Mass [kg], log-uniform. Default ``[0.5, 5]``.
    k_ground : [float, float]
        Ground spring of each mass [N/m] (0 with probability ``p_free``). Default ``[0.2, 4]``.
    p_free : float
        Probability that a mass has no ground spring (a rigid-body mode) [-]. Default 0.3.
    k_negative : [float, float]
        Magnitude of the negative ground spring of an unstable agent [N/m]. Default ``[0.2, 2]``.
    k_internal : [float, float]
        Spring between consecutive masses of an agent [N/m], > 0. Default ``[1, 8]``.
    c_ground, c_internal : [float, float]
        Dampers to the ground and between masses [N s/m]. Default ``[0, 0.5]`` and ``[0.05, 1]``.
    gain : [float, float]
        Actuator gain [N per input unit]. Default ``[0.5, 2]``.
    lag : [float, float]
        Actuator time constant ``tau`` [s]. Default ``[0.05, 0.5]``.
    k_coupling, c_coupling : [float, float]
        Coupling spring [N/m] and damper [N s/m] of each edge. Default ``[0.2, 2]`` and ``[0, 0.5]``.
    vertices : [int, int]
        Vertices per agent ``L`` [-], ``2..4``. Default ``[2, 4]``.
    uncertain : list of str
        The parameters an agent may draw as uncertain: ``mass``, ``stiffness``, ``damping``, ``gain``,
        ``coupling`` (an agent without couplings skips ``coupling``). Default all five.
    uncertainty : [float, float]
        Relative spread ``delta`` of an uncertain parameter [-], ``< 1``. Default ``[0.1, 0.4]``.
    sensors : list of str
        Sensor kinds: ``position``, ``full``, ``random``. Default all three.
    p_discrete : float
        Probability that the system is given in discrete time (ZOH at ``Ts``) [-]. Default 0.25.
    Ts : float
        Sample time of a discrete-time draw [s] (a run of it must use this ``Ts``). Default 0.1.
    x0_position : [float, float]
        Magnitude of each initial position [m] (random sign). Default ``[0.1, 0.5]``.
    x0_velocity : float
        Bound on each initial velocity [m/s]. Default 0.1.
    u_margin : [float, float]
        Factor on the force rule of ``u_max`` (module docstring) [-], ``>= 1``. Default ``[1.5, 3]``.
    move_time : float
        Time in which ``u_max`` could move the heaviest mass over the largest ``|p0|`` [s]. Default 2.
    M_position, M_velocity : [float, float]
        Diagonal state weights of positions [1/m^2] and velocities [s^2/m^2]. Default ``[0.5, 2]``
        and ``[0.05, 0.5]``.
    M_lag : float
        State weight of a lag state [1/N^2]. Default 0.
    rho : [float, float]
        Cost of the full input relative to a unit position error, ``R_h = rho_h / u_max_h^2`` [-],
        log-uniform. Default ``[0.01, 0.1]``.
    """

    agents: tuple[int, int] = (2, 4)
    graphs: tuple[str, ...] = GRAPHS
    p_edge: float = 0.5
    dof: tuple[int, int] = (1, 3)
    inputs: tuple[int, int] = (1, 3)
    p_lag: float = 0.3
    p_unstable: float = 0.3
    mass: tuple[float, float] = (0.5, 5.0)
    k_ground: tuple[float, float] = (0.2, 4.0)
    p_free: float = 0.3
    k_negative: tuple[float, float] = (0.2, 2.0)
    k_internal: tuple[float, float] = (1.0, 8.0)
    c_ground: tuple[float, float] = (0.0, 0.5)
    c_internal: tuple[float, float] = (0.05, 1.0)
    gain: tuple[float, float] = (0.5, 2.0)
    lag: tuple[float, float] = (0.05, 0.5)
    k_coupling: tuple[float, float] = (0.2, 2.0)
    c_coupling: tuple[float, float] = (0.0, 0.5)
    vertices: tuple[int, int] = (2, 4)
    uncertain: tuple[str, ...] = UNCERTAIN
    uncertainty: tuple[float, float] = (0.1, 0.4)
    sensors: tuple[str, ...] = SENSORS
    p_discrete: float = 0.25
    Ts: float = 0.1
    x0_position: tuple[float, float] = (0.1, 0.5)
    x0_velocity: float = 0.1
    u_margin: tuple[float, float] = (1.5, 3.0)
    move_time: float = 2.0
    M_position: tuple[float, float] = (0.5, 2.0)
    M_velocity: tuple[float, float] = (0.05, 0.5)
    M_lag: float = 0.0
    rho: tuple[float, float] = (0.01, 0.1)

    def __post_init__(self) -> None:
        s = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        w = lambda k: f"generate.{k}"  # noqa: E731
        s("agents", _range(w("agents"), self.agents, 1, integer=True))
        s("dof", _range(w("dof"), self.dof, 1, 3, integer=True))
        s("inputs", _range(w("inputs"), self.inputs, 1, 3, integer=True))
        s("vertices", _range(w("vertices"), self.vertices, 1, 4, integer=True))
        s("graphs", _choices(w("graphs"), self.graphs, GRAPHS))
        s("sensors", _choices(w("sensors"), self.sensors, SENSORS))
        s("uncertain", _choices(w("uncertain"), self.uncertain, UNCERTAIN))
        for k in ("p_edge", "p_lag", "p_unstable", "p_free", "p_discrete"):
            s(k, _probability(w(k), getattr(self, k)))
        for k in ("mass", "k_internal", "k_negative", "k_coupling", "gain", "lag", "rho"):
            v = _range(w(k), getattr(self, k), 0.0)
            if v[0] <= 0:
                raise ConfigError(f"{w(k)}: must be > 0, got {list(v)!r}")
            s(k, v)
        for k in ("k_ground", "c_ground", "c_internal", "c_coupling", "x0_position", "M_position", "M_velocity"):
            s(k, _range(w(k), getattr(self, k), 0.0))
        s("uncertainty", _range(w("uncertainty"), self.uncertainty, 0.0, 0.95))
        s("u_margin", _range(w("u_margin"), self.u_margin, 1.0))
        for k in ("Ts", "move_time"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
                raise ConfigError(f"{w(k)}: must be a positive number of seconds, got {v!r}")
            s(k, float(v))
        for k in ("x0_velocity", "M_lag"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < math.inf:
                raise ConfigError(f"{w(k)}: must be a finite number >= 0, got {v!r}")
            s(k, float(v))
        if self.M_position[1] <= 0:
            raise ConfigError(f"generate.M_position: some position weight must be > 0, got {list(self.M_position)}")
        if max(self.x0_position) <= 0 and self.x0_velocity <= 0:
            raise ConfigError("generate.x0_position: the start is the origin (give x0_position or x0_velocity > 0)")
        if 2 ** len(self.uncertain) < self.vertices[0]:
            raise ConfigError(
                f"generate.vertices: {self.vertices[0]} vertices need at least "
                f"{math.ceil(math.log2(self.vertices[0]))} uncertain parameters, got {list(self.uncertain)}"
            )

    def as_config(self) -> dict[str, Any]:
        """The fields as plain values (lists for pairs), e.g. for a report of what was drawn from."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}


# -- what one agent is made of ---------------------------------------------------------------------
@dataclass(frozen=True)
class _Physics:
    """One agent's nominal parameters (the centre of its vertices' factors is 1)."""

    masses: Array  # (d,)
    k_ground: Array  # (d,) may be negative at mass 0
    c_ground: Array
    k_internal: Array  # (d - 1,)
    c_internal: Array
    push: tuple[int, ...]  # the mass each input pushes
    gains: Array  # (m,)
    lags: tuple[float | None, ...]  # tau per input, None: direct

    @property
    def d(self) -> int:
        return len(self.masses)

    @property
    def m(self) -> int:
        return len(self.gains)

    @property
    def n(self) -> int:
        return 2 * self.d + sum(t is not None for t in self.lags)


@dataclass(frozen=True)
class _Edge:
    """A spring-damper between mass ``a`` of agent ``dst`` and mass ``b`` of agent ``src``, felt by ``dst``."""

    src: int
    dst: int
    a: int
    b: int
    k: float
    c: float


@dataclass(frozen=True)
class Draw:
    """What :func:`draw` made: the system, a one-line description, and how many draws ``accept`` refused."""

    system: System
    description: str
    redraws: int
    graph: str
    unstable: tuple[bool, ...]
    sensors: tuple[str, ...]
    uncertain: tuple[tuple[str, ...], ...]


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _log_uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))


def _integer(rng: np.random.Generator, r: tuple[int, int]) -> int:
    return int(rng.integers(r[0], r[1] + 1))


def _graph(rng: np.random.Generator, kind: str, N: int, p_edge: float) -> tuple[str, list[tuple[int, int]]]:
    """``(kind as built, directed edges (src, dst))``; an undirected edge is both directions."""
    if N == 1:
        return "single", []
    if kind == "ring" and N < 3:
        kind = "chain"
    if kind == "directed-ring" and N < 3:
        kind = "predecessor"
    if kind == "predecessor":
        return kind, [(i - 1, i) for i in range(1, N)]
    if kind == "directed-ring":
        return kind, [((i - 1) % N, i) for i in range(N)]
    if kind == "chain":
        pairs = [(i, i + 1) for i in range(N - 1)]
    elif kind == "ring":
        pairs = [(i, (i + 1) % N) for i in range(N)]
    elif kind == "star":
        pairs = [(0, i) for i in range(1, N)]
    else:
        for _ in range(ER_ATTEMPTS):
            pairs = [(i, j) for i in range(N) for j in range(i + 1, N) if rng.random() < p_edge]
            if _connected(N, pairs):
                break
        else:
            raise ConfigError(
                f"generate.p_edge: {p_edge} gave no connected graph of {N} agents in {ER_ATTEMPTS} draws; raise p_edge"
            )
    return kind, [e for i, j in pairs for e in ((i, j), (j, i))]


def _connected(N: int, pairs: list[tuple[int, int]]) -> bool:
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for a, b in pairs:
            for u, v in ((a, b), (b, a)):
                if u == i and v not in seen:
                    seen.add(v)
                    todo.append(v)
    return len(seen) == N


def _physics(rng: np.random.Generator, spec: RandomSpec) -> tuple[_Physics, bool]:
    d = _integer(rng, spec.dof)
    m = _integer(rng, (min(spec.inputs[0], d + 1), min(spec.inputs[1], d + 1)))  # at most one redundant actuator
    masses = np.array([_log_uniform(rng, spec.mass) for _ in range(d)])
    kg = np.array([0.0 if rng.random() < spec.p_free else _uniform(rng, spec.k_ground) for _ in range(d)])
    unstable = bool(rng.random() < spec.p_unstable)
    if unstable:
        kg[0] = -_uniform(rng, spec.k_negative)
    cg = np.array([_uniform(rng, spec.c_ground) for _ in range(d)])
    ki = np.array([_uniform(rng, spec.k_internal) for _ in range(d - 1)])
    ci = np.array([_uniform(rng, spec.c_internal) for _ in range(d - 1)])
    others = list(rng.permutation(np.arange(1, d)))
    push = [0] + [int(others.pop(0)) if others else int(rng.integers(0, d)) for _ in range(m - 1)]
    gains = np.array([_uniform(rng, spec.gain) for _ in range(m)])
    lags = tuple(_uniform(rng, spec.lag) if rng.random() < spec.p_lag else None for _ in range(m))
    return _Physics(masses, kg, cg, ki, ci, tuple(push), gains, lags), unstable


def _stiffness(ph: _Physics, edges_in: list[_Edge], f: dict[str, float], ground: Array) -> Array:
    """The agent's ``K`` at factors ``f``: its ``ground`` springs, the springs between its masses, its couplings'."""
    K = np.diag(ground * f["stiffness"])
    for k in range(ph.d - 1):
        v = ph.k_internal[k] * f["stiffness"]
        K[k : k + 2, k : k + 2] += v * np.array([[1.0, -1.0], [-1.0, 1.0]])
    for e in edges_in:
        K[e.a, e.a] += e.k * f["coupling"]
    return K


def _unstable(ph: _Physics, edges_in: list[_Edge]) -> _Physics:
    """Mass 1's negative spring made strong enough for ``K`` to have a negative eigenvalue at the centre.

    The other springs (to the ground, between the masses, the couplings') stiffen the chain: with them
    ``K_0`` positive definite, ``K_0 + k e_1 e_1'`` is indefinite iff ``k < -1 / (e_1' K_0^-1 e_1)``; so the
    drawn ``-k_negative`` is shifted by that threshold (0 when ``K_0`` is singular: a free mode)."""
    ground = ph.k_ground.copy()
    ground[0] = 0.0
    K0 = _stiffness(ph, edges_in, dict.fromkeys(UNCERTAIN, 1.0), ground)
    shift = 1.0 / float(np.linalg.solve(K0, np.eye(ph.d)[0])[0]) if np.linalg.eigvalsh(K0)[0] > 1e-9 else 0.0
    ground[0] = ph.k_ground[0] - shift
    return replace(ph, k_ground=ground)


def _enters(param: str, ph: _Physics, edges_in: list[_Edge]) -> bool:
    """Whether ``param`` enters the agent's matrices (a free single mass has no stiffness to be uncertain)."""
    if param == "stiffness":
        return ph.d > 1 or bool(np.any(ph.k_ground != 0))
    if param == "damping":
        return bool(np.any(ph.c_ground != 0) or np.any(ph.c_internal != 0) or any(e.c != 0 for e in edges_in))
    if param == "coupling":
        return bool(edges_in)
    return True  # mass and gain: every agent has both


def _signs(rng: np.random.Generator, n_params: int, L: int) -> Array:
    """``(n_params, L)`` signs in {-1, +1}: each row has both, the columns (vertices) are distinct."""
    corners = np.array([[1.0 if (c >> p) & 1 else -1.0 for p in range(n_params)] for c in range(2**n_params)]).T
    while True:
        S = corners[:, rng.choice(2**n_params, size=L, replace=False)]
        if L < 2 or all(len(set(row)) == 2 for row in S):
            return S


def _matrices(ph: _Physics, edges_in: list[_Edge], f: dict[str, float]) -> tuple[Array, Array]:
    """Continuous ``(A_ii, B_i)`` at the parameter factors ``f`` (1: nominal); ``A_ij``: :func:`_coupling_block`."""
    d, n, m = ph.d, ph.n, ph.m
    mass = ph.masses * f["mass"]
    K = _stiffness(ph, edges_in, f, ph.k_ground)  # a neighbour's spring pulls this mass back: its share is in A_ii
    C = np.diag(ph.c_ground * f["damping"])
    for k in range(d - 1):
        C[k : k + 2, k : k + 2] += ph.c_internal[k] * f["damping"] * np.array([[1.0, -1.0], [-1.0, 1.0]])
    for e in edges_in:
        C[e.a, e.a] += e.c * f["coupling"]
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    A[:d, d : 2 * d] = np.eye(d)
    A[d : 2 * d, :d] = -K / mass[:, None]
    A[d : 2 * d, d : 2 * d] = -C / mass[:, None]
    at = 2 * d
    for h in range(m):
        g = ph.gains[h] * f["gain"]
        a = ph.push[h]
        if ph.lags[h] is None:
            B[d + a, h] = g / mass[a]
        else:
            tau = ph.lags[h]
            A[d + a, at] = 1.0 / mass[a]
            A[at, at] = -1.0 / tau
            B[at, h] = g / tau
            at += 1
    return A, B


def _coupling_block(e: _Edge, ph_dst: _Physics, ph_src: _Physics, f: dict[str, float]) -> Array:
    """``A_ij`` of one edge at the receiver's factors: its mass ``a`` pulled by the source's mass ``b``."""
    out = np.zeros((ph_dst.n, ph_src.n))
    ma = ph_dst.masses[e.a] * f["mass"]
    out[ph_dst.d + e.a, e.b] = e.k * f["coupling"] / ma
    out[ph_dst.d + e.a, ph_src.d + e.b] = e.c * f["coupling"] / ma
    return out


def _u_max(
    ph: _Physics,
    edges_in: list[_Edge],
    x0: Array,
    up: dict[str, float],
    down: dict[str, float],
    margin: float,
    move_time: float,
) -> Array:
    """The rule of the module docstring: ``margin * (|u_hold| + u_move)`` per input."""
    d = ph.d
    K = _stiffness(ph, edges_in, up, ph.k_ground)
    G = np.zeros((d, ph.m))
    for h, a in enumerate(ph.push):
        G[a, h] = ph.gains[h] * down["gain"]
    hold = np.linalg.lstsq(G, K @ x0[:d], rcond=None)[0]
    # the distance to travel: the largest position, or what the largest velocity covers in move_time / 2;
    # a start at the origin (possible only with zero ranges) still gets the bound of one unit of reach
    reach = max(float(np.max(np.abs(x0[:d]))), float(np.max(np.abs(x0[d : 2 * d]))) * move_time / 2) or 1.0
    move = 2.0 * float(np.max(ph.masses)) * up["mass"] * reach / move_time**2 / (ph.gains * down["gain"])
    return margin * (np.abs(hold) + move)


def _sensor(rng: np.random.Generator, kind: str, ph: _Physics) -> Array:
    n, d = ph.n, ph.d
    if kind == "full":
        return np.eye(n)
    if kind == "position":
        return np.hstack([np.eye(d), np.zeros((d, n - d))])
    while True:
        C = rng.standard_normal((int(rng.integers(1, n + 1)), n))
        if np.linalg.matrix_rank(C) == C.shape[0]:
            return C


def _edges(
    rng: np.random.Generator,
    links: list[tuple[int, int]],
    phys: tuple[_Physics, ...],
    undirected: bool,
    spec: RandomSpec,
) -> list[_Edge]:
    """Each directed link's spring-damper; both directions of an undirected one are the same physical spring."""
    edges: list[_Edge] = []
    spring: dict[tuple[int, int], tuple[int, int, float, float]] = {}
    for src, dst in links:
        key = (min(src, dst), max(src, dst))
        if undirected and key in spring:  # the same k, c and masses, seen from the other end
            b_, a_, k, c = spring[key]
            edges.append(_Edge(src, dst, a_, b_, k, c))
            continue
        a, b = int(rng.integers(phys[dst].d)), int(rng.integers(phys[src].d))
        k, c = _uniform(rng, spec.k_coupling), _uniform(rng, spec.c_coupling)
        spring[key] = (a, b, k, c)
        edges.append(_Edge(src, dst, a, b, k, c))
    return edges


def _vertex_factors(rng: np.random.Generator, spec: RandomSpec, ph: _Physics, edges_in: list[_Edge]) -> tuple:
    """``(uncertain parameters, factors per vertex, factors at the worst-up, at the worst-down)`` of one agent."""
    L = _integer(rng, spec.vertices)
    pool = [p for p in spec.uncertain if _enters(p, ph, edges_in)]
    need = max(1, math.ceil(math.log2(L))) if L > 1 else 0
    count = _integer(rng, (min(need, len(pool)), len(pool))) if L > 1 else 0
    chosen = tuple(sorted(rng.choice(pool, size=count, replace=False).tolist(), key=UNCERTAIN.index))
    L = min(L, 2 ** len(chosen)) if chosen else 1  # nothing uncertain that enters this agent: one vertex
    S = _signs(rng, len(chosen), L) if chosen else np.zeros((0, 1))
    delta = {p: _uniform(rng, spec.uncertainty) for p in chosen}
    factors = [
        {p: 1.0 + (S[chosen.index(p), l] * delta[p] if p in chosen else 0.0) for p in UNCERTAIN} for l in range(L)
    ]
    return (
        chosen,
        factors,
        {p: 1.0 + delta.get(p, 0.0) for p in UNCERTAIN},
        {p: 1.0 - delta.get(p, 0.0) for p in UNCERTAIN},
    )


def _attempt(seed: int, attempt: int, spec: RandomSpec) -> Draw:
    seeds = np.random.SeedSequence([seed, attempt]).spawn(len(STREAMS))
    rs = {k: np.random.default_rng(s) for k, s in zip(STREAMS, seeds)}
    N = _integer(rs["size"], spec.agents)
    kinds = [g for g in spec.graphs if N >= 3 or g not in ("ring", "directed-ring")] or list(spec.graphs)
    kind, links = _graph(rs["size"], kinds[int(rs["size"].integers(len(kinds)))], N, spec.p_edge)
    phys, unstable = zip(*(_physics(rs["physics"], spec) for _ in range(N)))
    edges = _edges(rs["physics"], links, phys, kind not in DIRECTED, spec)
    into = [[e for e in edges if e.dst == i] for i in range(N)]
    phys = tuple(_unstable(ph, into[i]) if unstable[i] else ph for i, ph in enumerate(phys))
    agents, couplings, uncertain_of, sensors = [], [], [], []
    ru, rsn, rst, rw = rs["uncertainty"], rs["sensors"], rs["start"], rs["weights"]
    for i, ph in enumerate(phys):
        chosen, factors, up, down = _vertex_factors(ru, spec, ph, into[i])
        x0 = np.zeros(ph.n)
        x0[: ph.d] = [_uniform(rst, spec.x0_position) * (1.0 if rst.random() < 0.5 else -1.0) for _ in range(ph.d)]
        x0[ph.d : 2 * ph.d] = [rst.uniform(-spec.x0_velocity, spec.x0_velocity) for _ in range(ph.d)]
        u_max = _u_max(ph, into[i], x0, up, down, _uniform(rw, spec.u_margin), spec.move_time)
        M = np.diag(
            [_uniform(rw, spec.M_position) for _ in range(ph.d)]
            + [_uniform(rw, spec.M_velocity) for _ in range(ph.d)]
            + [spec.M_lag] * (ph.n - 2 * ph.d)
        )
        R = np.diag([_log_uniform(rw, spec.rho) / u**2 for u in u_max])
        skind = spec.sensors[int(rsn.integers(len(spec.sensors)))]
        mats = [_matrices(ph, into[i], f) for f in factors]
        names = (
            [f"p{k + 1}" for k in range(ph.d)]
            + [f"v{k + 1}" for k in range(ph.d)]
            + [f"f{h + 1}" for h, t in enumerate(ph.lags) if t is not None]
        )
        agents.append(
            Agent(
                name=f"g{i}",
                A=tuple(A for A, _ in mats),
                B=tuple(B for _, B in mats),
                C=_sensor(rsn, skind, ph),
                M=M,
                R=R,
                u_max=u_max,
                x0=x0,
                state_names=tuple(names),
            )
        )
        for e in into[i]:
            blocks = tuple(_coupling_block(e, ph, phys[e.src], f) for f in factors)
            same = all(np.array_equal(b, blocks[0]) for b in blocks)
            couplings.append(Coupling(src=f"g{e.src}", dst=f"g{i}", A=blocks[:1] if same else blocks))
        uncertain_of.append(chosen)
        sensors.append(skind)
    system = System(agents=tuple(agents), couplings=tuple(couplings), time="continuous", name="random")
    discrete = rs["size"].random() < spec.p_discrete
    if discrete:
        system = _discrete(system, spec.Ts)
    desc = (
        f"N={N} {kind} n={'/'.join(str(a.n_x) for a in system.agents)} "
        f"m={'/'.join(str(a.n_u) for a in system.agents)} L={'/'.join(str(a.n_vertices) for a in system.agents)} "
        f"{'dt' if discrete else 'ct'} unstable={sum(unstable)} C={'/'.join(s[:3] for s in sensors)}"
    )
    return Draw(
        system=system,
        description=desc,
        redraws=attempt,
        graph=kind,
        unstable=tuple(unstable),
        sensors=tuple(sensors),
        uncertain=tuple(uncertain_of),
    )


def _discrete(system: System, Ts: float) -> System:
    """The same system in discrete time: each vertex's exact ZOH at ``Ts`` (neighbours held over a sample)."""
    dsys = discretise(system, Ts)
    agents, couplings = [], []
    for i, a in enumerate(system.agents):
        verts = dsys.vertices[i]
        agents.append(replace(a, A=tuple(v.A for v in verts), B=tuple(v.B for v in verts)))
        for b, j in enumerate(system.neighbours(i)):
            blocks = tuple(v.D_block(b) for v in verts)
            same = all(np.array_equal(x, blocks[0]) for x in blocks)
            couplings.append(Coupling(src=system.agents[j].name, dst=a.name, A=blocks[:1] if same else blocks))
    return System(agents=tuple(agents), couplings=tuple(couplings), time="discrete", name=system.name)


def draw(
    seed: int | np.random.Generator,
    spec: RandomSpec | None = None,
    *,
    accept: Callable[[System], str | None] | None = None,
    **overrides: Any,
) -> Draw:
    """One system from ``seed`` (an integer >= 0, or a Generator that gives one) and ``spec`` (defaults; keyword
    ``overrides`` replace its fields), with its description. ``accept(system)`` returns None to keep it or why not;
    a refused draw is redrawn from the next attempt's streams, at most :data:`MAX_ATTEMPTS` times."""
    if isinstance(seed, np.random.Generator):
        seed = int(seed.integers(2**63))
    integer("generate.seed", seed, 0, numpy=True)
    spec = spec or RandomSpec()
    if overrides:
        unknown = sorted(set(overrides) - {f.name for f in fields(RandomSpec)})
        if unknown:
            raise ConfigError(
                f"generate.{unknown[0]}: unknown setting (known: {', '.join(f.name for f in fields(RandomSpec))})"
            )
        spec = replace(spec, **overrides)
    why = ""
    for attempt in range(MAX_ATTEMPTS):
        d = _attempt(int(seed), attempt, spec)
        why = accept(d.system) if accept is not None else None
        if why is None:
            return d
    raise ConfigError(f"generate: seed {seed}: {MAX_ATTEMPTS} draws refused, the last because {why}")


def random_system(seed: int | np.random.Generator, spec: RandomSpec | None = None, **overrides: Any) -> System:
    """:func:`draw`'s system: one seed, one :class:`System`, reproducibly."""
    return draw(seed, spec, **overrides).system


__all__ = ["DIRECTED", "Draw", "GRAPHS", "MAX_ATTEMPTS", "RandomSpec", "SENSORS", "UNCERTAIN", "draw", "random_system"]
