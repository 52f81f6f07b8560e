"""Three more case studies beside the paper's chain: generators of a continuous-time :class:`System`.

Each generator is a frozen, validated dataclass like :class:`~rdlmpc.plant.model.ChainSpec`:
its fields are its config table (``[platoon]``, ``[grid]``, ``[ring]``), :meth:`as_config`
gives that table back, :meth:`system` builds the :class:`~rdlmpc.plant.system.System`
(``time = "continuous"``, exact ZOH at the run's ``Ts``) and :meth:`with_count` gives a copy
with another number of agents. Every matrix is in SI units (or the scaled units a docstring
states); every polytope is *exact* in continuous time: the matrices are affine in the
uncertain parameters as written (``1/tau``, ``1/m``, ``s/m``) and the parameter box maps onto
the convex hull of the listed vertices. (After the ZOH at ``Ts`` the hull of the discretised
vertices only approximates the discretised set: :func:`~rdlmpc.plant.hull.hull_error`.)

* :class:`PlatoonSpec`: a string of cars, predecessor-follower (a directed path), third-order
  longitudinal model with an uncertain powertrain lag (2 vertices per vehicle).
* :class:`GridSpec`: a ``rows x cols`` formation of planar robots tied by spring-dampers to up to
  four neighbours, uncertain mass (2 vertices, coupling ``A_ij`` per vertex).
* :class:`RingSpec`: a ring of small surface vessels joined by elastic booms, uncertain mass and
  drag (4 vertices per vessel), two splayed thrusters (a non-diagonal ``B``), anisotropic
  chord-wise couplings.

Pure code: numpy only (besides :mod:`.system` and :mod:`.casebase`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .casebase import Formation, Generator, cycled, fraction, x0_pattern
from .system import Coupling, System
from .validate import Array, ConfigError, count, nonnegative, number, positive

#: Golden angle (rad): successive robots of a formation are displaced in well-spread directions.
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def _rot(angle: float) -> Array:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


# -- 1. vehicle platoon ------------------------------------------------------------------------
PLATOON_STATES = ("gap_error", "speed_error", "force")
PLATOON_INPUTS = ("force_cmd",)
#: The vehicle measures its gap (radar) and its speed (wheel odometry); the force is estimated.
C_PLATOON = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class PlatoonSpec(Generator):
    """A platoon of ``n`` cars on a straight road, predecessor-follower, constant desired gap.

    Units: mass in tonnes (1000 kg), force in kN, so ``kN / t = m/s^2``; lengths in m, speeds in
    m/s, time in s. States are deviations from steady cruise at the reference speed ``v_ref``
    with the desired gap ``d`` (constant-spacing policy). Vehicle ``i`` (agent ``v<i>``)::

        e_i' = dv_{i-1} - dv_i           gap error e_i = p_{i-1} - p_i - d     (dv_{-1} = 0)
        dv_i' = (F_i - c dv_i) / m_i     speed error dv_i = v_i - v_ref
        F_i'  = (u_i - F_i) / tau_i      traction / brake force beyond the cruise force

    The leader (``i = 0``) has no predecessor: it follows a virtual vehicle moving at
    ``v_ref`` (``e_0 = p_ref - p_0``). Follower ``i`` hears only vehicle ``i - 1``: a directed
    path, ``A_{i,i-1} = [[0, 1, 0], [0, 0, 0], [0, 0, 0]]``. The powertrain lag ``tau_i`` is
    uncertain in ``[lag_min, lag_max]``: the matrices are affine in ``1/tau``, so the two vertices
    (vertex 0 at ``lag_min``, vertex 1 at ``lag_max``) span it exactly. Measured: gap and speed.

    Parameters
    ----------
    n_vehicles : int
        Number of vehicles (>= 2: a platoon needs a follower).
    mass : float or list of float
        Mass per vehicle [t], > 0. A list is a pattern cycled over the vehicles (vehicle ``i``
        gets ``mass[i mod len]``), so ``n_vehicles`` values give each its own. Default
        ``[1.0, 1.2, 0.9, 1.1]``: small to mid-size cars.
    drag : float
        Linearised resistance ``c = d(F_drag)/dv`` at the cruise speed [kN s/m], >= 0. Default
        0.02: ``rho C_d A v_ref = 1.2 kg/m^3 * 0.7 m^2 * 25 m/s = 21 kg/s``.
    lag_min, lag_max : float
        Bounds of the powertrain / brake time constant ``tau`` [s], ``0 < lag_min <= lag_max``.
        Default 0.2 and 0.5 s.
    u_max : float
        Bound on the force command ``|u_i|`` [kN], > 0. Default 3.0 (2.5 to 3.3 m/s^2 for these
        masses: firm but not emergency acceleration or braking).
    x0 : list of float
        Initial ``[gap_error, speed_error, force]`` [m, m/s, kN] of every vehicle (3 values) or a pattern of
        ``k`` vehicles cycled (3k). Default ``[0, 2, 0.04]``: the reference speed has just dropped
        by 2 m/s (the platoon is asked to slow down), every car at its desired gap in steady
        cruise at the old speed (force ``c * 2 m/s = 0.04 kN`` above the new cruise force).
    M : float or list of float
        Diagonal state weight (``[gap, speed, force]``) [1/state^2], >= 0. Default ``[1, 1, 0]``.
    R : float
        Input weight [1/kN^2], > 0. Default 10: the centralised LQR at ``Ts = 0.1 s`` on the
        default case then peaks at about half of ``u_max`` (a 1.3 to 1.8 m/s^2 brake).
    state_units, input_units, output_units : str or list of str
        Units of ``[gap_error, speed_error, force]``, of the force command and of the measured
        ``[gap, speed]`` (one string for all, or one per entry), shown by figures, exports and views.
        Default ``["m", "m/s", "kN"]``, ``["kN"]``, ``["m", "m/s"]``.
    """

    n_vehicles: int = 4
    mass: tuple[float, ...] | float = (1.0, 1.2, 0.9, 1.1)
    drag: float = 0.02
    lag_min: float = 0.2
    lag_max: float = 0.5
    u_max: float = 3.0
    x0: tuple[float, ...] = (0.0, 2.0, 0.04)
    M: tuple[float, ...] | float = (1.0, 1.0, 0.0)
    R: float = 10.0
    state_units: tuple[str, ...] | str = ("m", "m/s", "kN")
    input_units: tuple[str, ...] | str = ("kN",)
    output_units: tuple[str, ...] | str = ("m", "m/s")

    TABLE = "platoon"
    NX = 3
    NU = 1
    NY = 2

    def __post_init__(self) -> None:
        count("platoon.n_vehicles", self.n_vehicles, 2, "a platoon")
        self._check("mass")
        self._set("drag", nonnegative("platoon.drag", self.drag, "drag"))
        self._set("lag_min", positive("platoon.lag_min", self.lag_min, "the lag"))
        self._set("lag_max", positive("platoon.lag_max", self.lag_max, "the lag"))
        if self.lag_max < self.lag_min:
            raise ConfigError(f"platoon.lag_max: must be >= lag_min = {self.lag_min}, got {self.lag_max}")
        self._check("u_max")
        self._set("x0", x0_pattern("platoon.x0", self.x0, self.NX))
        self._check("M", "R")
        self._check_units()

    def with_count(self, n: int) -> "PlatoonSpec":
        """A copy with ``n`` vehicles (the patterns cycled over them)."""
        return replace(self, n_vehicles=n)

    @property
    def n_agents(self) -> int:
        return self.n_vehicles

    def masses(self) -> tuple[float, ...]:
        return tuple(cycled(self.mass, i) for i in range(self.n_vehicles))

    def neighbours(self, i: int) -> tuple[int, ...]:
        """The predecessor only: ``(i - 1,)``, none for the leader."""
        return (i - 1,) if i > 0 else ()

    def lags(self) -> tuple[float, float]:
        """The lags of the two vertices (vertex 0, vertex 1)."""
        return (self.lag_min, self.lag_max)

    # -- continuous-time matrices at a given lag --------------------------------------------
    def A_ii(self, i: int, tau: float) -> Array:
        m = cycled(self.mass, i)
        return np.array([[0.0, -1.0, 0.0], [0.0, -self.drag / m, 1.0 / m], [0.0, 0.0, -1.0 / tau]])

    def B_i(self, i: int, tau: float) -> Array:
        return np.array([[0.0], [0.0], [1.0 / tau]])

    def A_ij(self, i: int, j: int) -> Array:
        """Follower ``i``'s gap grows with its predecessor's speed error (zero for non-neighbours)."""
        out = np.zeros((self.NX, self.NX))
        if j in self.neighbours(i):
            out[0, 1] = 1.0
        return out

    def x0_of(self, i: int) -> list[float]:
        k = i % (len(self.x0) // self.NX)
        return list(self.x0[self.NX * k : self.NX * (k + 1)])

    def system(self) -> System:
        agents = []
        for i in range(self.n_vehicles):
            agents.append(
                self._agent(
                    f"v{i}",
                    tuple(self.A_ii(i, t) for t in self.lags()),
                    tuple(self.B_i(i, t) for t in self.lags()),
                    self.x0_of(i),
                    C=C_PLATOON,
                    state_names=PLATOON_STATES,
                    input_names=PLATOON_INPUTS,
                )
            )
        couplings = [Coupling(src=f"v{i - 1}", dst=f"v{i}", A=self.A_ij(i, i - 1)) for i in range(1, self.n_vehicles)]
        return System(agents=tuple(agents), couplings=tuple(couplings), time="continuous", name="platoon")


# -- 2. formation grid -------------------------------------------------------------------------
GRID_INPUTS = ("Fx", "Fy")


def squarest(n: int) -> tuple[int, int]:
    """``(rows, cols)`` with ``rows * cols = n``, ``rows <= cols`` and ``rows`` as large as possible.

    A prime ``n`` gives a single row ``(1, n)``.
    """
    count("grid.rows x grid.cols", n, 1, "a grid")
    rows = max(r for r in range(1, math.isqrt(n) + 1) if n % r == 0)
    return rows, n // rows


@dataclass(frozen=True)
class GridSpec(Formation):
    """A ``rows x cols`` formation of planar mobile robots tied by spring-dampers to their grid neighbours.

    SI units: kg, N, m, s. Robot ``(r, c)`` (agent ``r<r>_<c>``, row-major) has the state
    ``[px, py, vx, vy]`` (its deviation from its slot in the formation and its velocity) and the
    inputs ``[Fx, Fy]`` (a holonomic drive's force). With its up-to-4 neighbours ``N(i)``
    (left, right, up, down)::

        m_i p_i'' = F_i - k sum_{j in N(i)} (p_i - p_j) - b sum_{j in N(i)} (p_i' - p_j') - f p_i'

    The springs and dampers (physical tethers, or a formation-keeping inner loop that behaves as
    virtual ones) give the graph Laplacian: ``-k deg_i / m_i`` and ``-(b deg_i + f) / m_i`` in
    ``A_ii``, ``+k / m_i`` and ``+b / m_i`` in ``A_ij``. The mass is uncertain (payload):
    ``m_i in m_nom (1 -+ delta)``, vertex 0 the light one; every matrix is affine in ``1/m``, so
    ``A_ii``, ``B_i`` *and* ``A_ij`` are given per vertex of the receiving robot. Measured:
    positions.

    Parameters
    ----------
    rows, cols : int
        Grid size (>= 1 each, >= 2 robots: a formation needs a neighbour).
    mass : float or list of float
        Nominal mass [kg], > 0; a list is a pattern cycled over the robots (row-major).
        Default 2.0.
    mass_uncertainty : float
        Relative mass uncertainty ``delta`` [-] in ``[0, 1)``. Default 0.25 (1.5 to 2.5 kg).
    stiffness, damping : float
        Spring constant ``k`` [N/m] (> 0) and damper ``b`` [N s/m] (>= 0) of each link.
        Default 1.0 and 0.5.
    friction : float
        Viscous friction ``f`` to the ground [N s/m], >= 0. Default 0.4.
    u_max : float
        Bound on each force component [N], > 0. Default 1.0 (0.4 to 0.67 m/s^2).
    displacement : float
        Initial displacement [m] of every robot from its slot, >= 0, at rest; robot ``k``
        (row-major) in the direction ``k * 137.5 deg`` (the golden angle: a deterministic,
        well-spread pattern, the same for every run). Default 0.3.
    M : float or list of float
        Diagonal state weight ``[px, py, vx, vy]`` [1/state^2]. Default ``[1, 1, 0.1, 0.1]``.
    R : float
        Input weight [1/N^2], > 0. Default 0.3: the centralised LQR at ``Ts = 0.1 s`` on the
        default case peaks at about a quarter of ``u_max``.
    state_units, input_units, output_units : str or list of str
        Units of ``[px, py, vx, vy]``, of ``[Fx, Fy]`` and of the measured position (one string for
        all, or one per entry), shown by figures, exports and views.
        Default ``["m", "m", "m/s", "m/s"]``, ``["N", "N"]``, ``["m", "m"]``.
    """

    rows: int = 3
    cols: int = 3
    mass: tuple[float, ...] | float = 2.0
    mass_uncertainty: float = 0.25
    stiffness: float = 1.0
    damping: float = 0.5
    friction: float = 0.4
    u_max: float = 1.0
    displacement: float = 0.3
    M: tuple[float, ...] | float = (1.0, 1.0, 0.1, 0.1)
    R: float = 0.3
    state_units: tuple[str, ...] | str = ("m", "m", "m/s", "m/s")
    input_units: tuple[str, ...] | str = ("N", "N")
    output_units: tuple[str, ...] | str = ("m", "m")

    TABLE = "grid"
    INPUTS = GRID_INPUTS

    def __post_init__(self) -> None:
        count("grid.rows", self.rows, 1, "a grid")
        count("grid.cols", self.cols, 1, "a grid")
        if self.rows * self.cols < 2:
            raise ConfigError(
                f"grid.cols: a formation needs at least 2 robots, got rows x cols = {self.rows} x {self.cols}"
            )
        self._check("mass", "mass_uncertainty")
        self._set("stiffness", positive("grid.stiffness", self.stiffness, "the spring constant"))
        self._check("damping")
        self._set("friction", nonnegative("grid.friction", self.friction, "friction"))
        self._check("u_max", "displacement", "M", "R")
        self._check_units()

    def with_count(self, n: int) -> "GridSpec":
        """A copy with ``n`` robots, in the most square grid ``rows <= cols``, ``rows * cols = n``."""
        count("grid.rows x grid.cols", n, 2, "a formation")
        rows, cols = squarest(n)
        return replace(self, rows=rows, cols=cols)

    @property
    def n_agents(self) -> int:
        return self.rows * self.cols

    def agent_name(self, k: int) -> str:
        return f"r{k // self.cols}_{k % self.cols}"

    def neighbours(self, k: int) -> tuple[int, ...]:
        """Grid neighbours of robot ``k`` (row-major index), ascending."""
        r, c = divmod(k, self.cols)
        out = [
            rr * self.cols + cc
            for rr, cc in ((r - 1, c), (r, c - 1), (r, c + 1), (r + 1, c))
            if 0 <= rr < self.rows and 0 <= cc < self.cols
        ]
        return tuple(sorted(out))

    def vertex_masses(self, k: int) -> tuple[float, float]:
        m = cycled(self.mass, k)
        return (m * (1.0 - self.mass_uncertainty), m * (1.0 + self.mass_uncertainty))

    def vertex_params(self, k: int) -> tuple[tuple[float, ...], ...]:
        """``(m,)`` of the 2 vertices, light then heavy."""
        return tuple((m,) for m in self.vertex_masses(k))

    def link(self, k: int, j: int) -> Array:
        """Springs act in both directions alike: ``E_kj = I``."""
        return np.eye(2)

    def own_damping(self, k: int, m: float) -> Array:
        """Friction with the floor."""
        return self.friction * np.eye(2)

    def B_i(self, k: int, m: float) -> Array:
        return np.vstack([np.zeros((2, 2)), np.eye(2) / m])

    def x0_of(self, k: int) -> list[float]:
        a = self.displacement
        return [a * math.cos(GOLDEN_ANGLE * k), a * math.sin(GOLDEN_ANGLE * k), 0.0, 0.0]


# -- 3. ring of surface vessels ----------------------------------------------------------------
RING_INPUTS = ("thrust_port", "thrust_stbd")


@dataclass(frozen=True)
class RingSpec(Formation):
    """``n`` small autonomous surface vessels holding a closed ring of elastic booms (e.g. a containment boom).

    SI units: kg, N, m, s, angles in degrees. Vessel ``k`` (agent ``b<k>``) has its slot at the
    angle ``phi_k = 360 k / n`` on the ring and is held (by a separate heading loop, not modelled)
    at the heading ``psi_k = phi_k + 90 deg``, tangent to the ring. Its state is
    ``[px, py, vx, vy]`` in the world frame (deviation from the slot, velocity)::

        m p'' = R(psi) G T - s R(psi) diag(c_surge, c_sway) R(psi)' p' - sum_j [K_kj (p - p_j) + D_kj (p' - p_j')]

    * Thrust: two fixed thrusters (port, starboard) at the stern splayed by ``+-theta`` so their
      lines of action pass through the centre of mass (no yaw moment):
      ``G = [[cos theta, cos theta], [-sin theta, sin theta]]``, ``T`` the two thrusts. So ``B``
      is not diagonal, and differs from vessel to vessel with its heading.
    * Drag: linearised hull drag, larger in sway than in surge, rotated into the world frame:
      a non-diagonal ``A_ii``. Its scale ``s in 1 +- drag_uncertainty`` (fouling, sea state) is
      uncertain.
    * Booms: to each ring neighbour ``j = k +- 1 (mod n)`` an elastic boom at its rest length
      (no pretension), so to first order it resists only stretch along the chord ``e_kj``:
      ``K_kj = k e e'``, ``D_kj = b e e'`` (a 2x2 block, not diagonal).
    * Mass (with added mass) uncertain, ``m in m_nom (1 -+ mass_uncertainty)``.

    The matrices are affine in ``(1/m, s/m)``, and the box of ``(m, s)`` maps onto the convex
    quadrilateral whose corners are the 4 vertices, so the polytope is exact: vertex
    ``2 a + b`` has the light (``a = 0``) or heavy (``a = 1``) mass and the low (``b = 0``) or
    high (``b = 1``) drag. ``A_ij`` is given per vertex. Measured: positions (GNSS).

    Parameters
    ----------
    n : int
        Number of vessels (>= 3: a ring).
    mass : float or list of float
        Nominal effective mass [kg], > 0 (pattern cycled). Default 30.0 (a ~1.3 m vessel).
    mass_uncertainty : float
        Relative mass uncertainty [-] in ``[0, 1)``. Default 0.2.
    drag : list of float
        ``[c_surge, c_sway]`` [N s/m], each > 0. Default ``[10, 25]``.
    drag_uncertainty : float
        Relative drag uncertainty [-] in ``[0, 1)``. Default 0.5.
    stiffness, damping : float
        Boom ``k`` [N/m] (> 0) and ``b`` [N s/m] (>= 0). Default 20.0 and 5.0.
    thruster_angle : float
        ``theta`` [deg], in ``(0, 90)``. Default 30.0.
    u_max : float
        Bound on each thrust (forward or reverse) [N], > 0. Default 40.0 (with 20 N the per-agent LMI of eq. 20 has
        no solution from the initial deformation: its input bound holds over the whole invariant ellipsoid).
    displacement : float
        Initial elliptic deformation [m], >= 0: vessel ``k`` displaced radially by
        ``displacement * cos(2 phi_k)``, at rest. Default 0.2.
    M : float or list of float
        Diagonal state weight ``[px, py, vx, vy]`` [1/state^2]. Default ``[1, 1, 0.1, 0.1]``.
    R : float
        Input weight [1/N^2], > 0. Default 0.003: the centralised LQR at ``Ts = 0.1 s`` on the
        default case peaks at about a third of ``u_max``.
    state_units, input_units, output_units : str or list of str
        Units of ``[px, py, vx, vy]``, of the thrusts ``[port, starboard]`` and of the measured
        position (one string for all, or one per entry), shown by figures, exports and views.
        Default ``["m", "m", "m/s", "m/s"]``, ``["N", "N"]``, ``["m", "m"]``.
    """

    n: int = 4
    mass: tuple[float, ...] | float = 30.0
    mass_uncertainty: float = 0.2
    drag: tuple[float, ...] = (10.0, 25.0)
    drag_uncertainty: float = 0.5
    stiffness: float = 20.0
    damping: float = 5.0
    thruster_angle: float = 30.0
    u_max: float = 40.0
    displacement: float = 0.2
    M: tuple[float, ...] | float = (1.0, 1.0, 0.1, 0.1)
    R: float = 0.003
    state_units: tuple[str, ...] | str = ("m", "m", "m/s", "m/s")
    input_units: tuple[str, ...] | str = ("N", "N")
    output_units: tuple[str, ...] | str = ("m", "m")

    TABLE = "ring"
    INPUTS = RING_INPUTS

    def __post_init__(self) -> None:
        count("ring.n", self.n, 3, "a ring")
        self._check("mass", "mass_uncertainty")
        if not isinstance(self.drag, (list, tuple)) or len(self.drag) != 2:
            raise ConfigError(f"ring.drag: expected [c_surge, c_sway], got {self.drag!r}")
        self._set("drag", tuple(positive(f"ring.drag[{h}]", v, "drag") for h, v in enumerate(self.drag)))
        self._set("drag_uncertainty", fraction("ring.drag_uncertainty", self.drag_uncertainty))
        self._set("stiffness", positive("ring.stiffness", self.stiffness, "the boom stiffness"))
        self._check("damping")
        theta = number("ring.thruster_angle", self.thruster_angle)
        if not 0.0 < theta < 90.0:
            raise ConfigError(
                f"ring.thruster_angle: must lie in (0, 90) degrees (else the thrusters cannot push "
                f"sideways and forwards), got {theta}"
            )
        self._set("thruster_angle", theta)
        self._check("u_max", "displacement", "M", "R")
        self._check_units()

    def with_count(self, n: int) -> "RingSpec":
        return replace(self, n=n)

    @property
    def n_agents(self) -> int:
        return self.n

    def neighbours(self, k: int) -> tuple[int, ...]:
        return tuple(sorted({(k - 1) % self.n, (k + 1) % self.n}))

    def slot_angle(self, k: int) -> float:
        """``phi_k`` [rad]."""
        return 2.0 * math.pi * k / self.n

    def heading(self, k: int) -> float:
        """``psi_k = phi_k + pi/2`` [rad]: tangent to the ring, counter-clockwise."""
        return self.slot_angle(k) + 0.5 * math.pi

    def allocation(self, k: int) -> Array:
        """World-frame force of unit thrusts: ``R(psi_k) G`` (2 x 2)."""
        t = math.radians(self.thruster_angle)
        G = np.array([[math.cos(t), math.cos(t)], [-math.sin(t), math.sin(t)]])
        return _rot(self.heading(k)) @ G

    def chord(self, k: int, j: int) -> Array:
        """Unit vector from slot ``k`` to slot ``j``."""
        d = np.array(
            [
                math.cos(self.slot_angle(j)) - math.cos(self.slot_angle(k)),
                math.sin(self.slot_angle(j)) - math.sin(self.slot_angle(k)),
            ]
        )
        return d / np.linalg.norm(d)

    def vertex_params(self, k: int) -> tuple[tuple[float, float], ...]:
        """``(m, s)`` of the 4 vertices, in vertex order (mass slowest)."""
        m = cycled(self.mass, k)
        dm, ds = self.mass_uncertainty, self.drag_uncertainty
        return tuple((m * fm, fs) for fm in (1.0 - dm, 1.0 + dm) for fs in (1.0 - ds, 1.0 + ds))

    def agent_name(self, k: int) -> str:
        return f"b{k}"

    def link(self, k: int, j: int) -> Array:
        """A boom resists stretch along its chord only: ``E_kj = e e'``."""
        e = self.chord(k, j)
        return np.outer(e, e)

    def own_damping(self, k: int, m: float, s: float) -> Array:
        """The hull's drag at scale ``s``, rotated into the world frame."""
        Rk = _rot(self.heading(k))
        return s * Rk @ np.diag(self.drag) @ Rk.T

    def B_i(self, k: int, m: float) -> Array:
        return np.vstack([np.zeros((2, 2)), self.allocation(k) / m])

    def x0_of(self, k: int) -> list[float]:
        phi = self.slot_angle(k)
        r = self.displacement * math.cos(2.0 * phi)
        return [r * math.cos(phi), r * math.sin(phi), 0.0, 0.0]


#: Config table name -> generator.
CASES = {"platoon": PlatoonSpec, "grid": GridSpec, "ring": RingSpec}

__all__ = ["CASES", "C_PLATOON", "GOLDEN_ANGLE", "GridSpec", "PlatoonSpec", "RingSpec", "squarest"]
