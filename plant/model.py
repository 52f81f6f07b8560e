"""The paper's coupled uncertain link chain (eq. 4-6, 35-38): a generator of a :class:`System`.

Link ``i`` of an ``N``-link chain (continuous time)::

    x_i' = A_ii(alpha_i) x_i + B_i u_i + sum_{j = i +- 1} A_ij x_j,      y_i = C_i x_i

    A_ii(alpha_i) = [[0, 1 + delta_i alpha_i], [-K_s/J_L, -B_L/J_L]]
    B_i = [0, 1/J_L]',   A_ij = c_i [[0, 0], [1, 0]],   C_i = [1, 0]

with ``alpha_i(t)`` in ``[-1, 1]`` (eq. 38). The paper's case (eq. 37) is ``N = 3``,
``J_L = 1``, ``K_s = 0.4``, ``B_L = 0``, ``c_i = 1`` and ``delta_i = 0.2``.

:meth:`ChainSpec.system` turns it into the general description
(:mod:`~rdlmpc.plant.system`): one agent per link with the two vertices ``alpha_i = -1, +1``,
continuous time, so at a sample time ``Ts`` (our assumption; the paper gives none) every
method sees exactly what it saw before the general systems: the per-agent models hold the
neighbour states over the sample like inputs, and the centralized controller uses the exact
ZOH of the whole chain at each of its ``2^N`` vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .discrete import zoh
from .system import UNIT_KEYS, Agent, Coupling, System, as_units
from .validate import Array, ConfigError, count

NX = 2  #: states per link: angle and angular rate
NU = 1  #: inputs per link: torque
NY = 1  #: outputs per link: angle
#: The chain's states, inputs and outputs, and their units (those of its parameters' docs).
STATE_NAMES, INPUT_NAMES = ("angle", "rate"), ("torque",)
STATE_UNITS, INPUT_UNITS, OUTPUT_UNITS = ("rad", "rad/s"), ("N m",), ("rad",)

C_LINK = np.array([[1.0, 0.0]])


def _per_link(name: str, value: float | tuple[float, ...] | list[float], n: int) -> tuple[float, ...]:
    """Broadcast a scalar to ``n`` links, or check a per-link list has ``n`` finite entries."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        values = (float(value),) * n
    elif isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ConfigError(f"{name}: expected {n} values (one per link), got {len(value)}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"{name}: every entry must be a number, got {list(value)!r}")
        values = tuple(float(v) for v in value)
    else:
        raise ConfigError(f"{name}: expected a number or a list of {n} numbers, got {type(value).__name__}")
    if not all(np.isfinite(values)):
        raise ConfigError(f"{name}: values must be finite, got {list(values)}")
    return values


@dataclass(frozen=True)
class ChainSpec:
    """A validated description of an ``N``-link chain.

    Scalars are broadcast to every link; a list gives one value per link.

    Parameters
    ----------
    n_links : int
        Number of links ``N`` (at least 2: a chain needs a neighbour).
    J_L, K_s, B_L : float or list of float
        Link inertia [kg m^2] (> 0), spring stiffness [N m/rad] (>= 0) and damping [N m s/rad]
        (>= 0), eq. 35.
    coupling : float or list of float
        Gain ``c_i`` of ``A_ij = c_i [[0, 0], [1, 0]]`` for both neighbours of link ``i`` [1/s^2].
    uncertainty : float or list of float
        Amplitude ``delta_i`` of ``alpha_i`` on the ``A_ii[0, 1]`` entry [-] (0.2 = 20 %).
    x0 : list of float
        Initial state ``[angle, rate]`` of every link (length 2) [rad, rad/s], or of the whole
        chain (length ``2N``).
    u_max : float or list of float
        Input (torque) bound ``|u_i| <= u_max_i`` [N m] (> 0), eq. 7.
    M, R : float
        Cost weights ``M_i = M I`` [1/state^2] and ``R_i = R I`` [1/(N m)^2] of eq. 14 (paper: 1
        and 1).
    state_units : str or list of str
        Units of ``[angle, rate]``, shown by figures, exports and views (one string for every entry, or one
        per entry). Default ``["rad", "rad/s"]``.
    input_units : str or list of str
        Units of the torque, shown by figures, exports and views (one string for every entry, or one
        per entry). Default ``["N m"]``.
    output_units : str or list of str
        Units of the measured angle, shown by figures, exports and views (one string for every entry, or one
        per entry). Default ``["rad"]``.
    """

    n_links: int = 3
    J_L: tuple[float, ...] | float = 1.0
    K_s: tuple[float, ...] | float = 0.4
    B_L: tuple[float, ...] | float = 0.0
    coupling: tuple[float, ...] | float = 1.0
    uncertainty: tuple[float, ...] | float = 0.2
    x0: tuple[float, ...] = (0.1, 0.0)
    u_max: tuple[float, ...] | float = 4.0
    M: float = 1.0
    R: float = 1.0
    state_units: tuple[str, ...] | str = STATE_UNITS
    input_units: tuple[str, ...] | str = INPUT_UNITS
    output_units: tuple[str, ...] | str = OUTPUT_UNITS

    def __post_init__(self) -> None:
        n = self.n_links
        count("chain.n_links", n, 2, "a chain", "links")
        for name in ("J_L", "K_s", "B_L", "coupling", "uncertainty", "u_max"):
            object.__setattr__(self, name, _per_link(f"chain.{name}", getattr(self, name), n))
        if min(self.J_L) <= 0:
            raise ConfigError(f"chain.J_L: inertia must be > 0, got {list(self.J_L)}")
        for name in ("K_s", "B_L", "uncertainty"):
            if min(getattr(self, name)) < 0:
                raise ConfigError(f"chain.{name}: must be >= 0, got {list(getattr(self, name))}")
        for name in ("M", "R"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
                raise ConfigError(f"chain.{name}: weight must be a number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if min(self.u_max) <= 0:
            raise ConfigError(f"chain.u_max: input bound must be > 0, got {list(self.u_max)}")
        x0 = tuple(self.x0) if isinstance(self.x0, (list, tuple)) else None
        if x0 is None or len(x0) not in (NX, NX * n):
            raise ConfigError(f"chain.x0: expected {NX} values (every link) or {NX * n} (whole chain), got {self.x0!r}")
        x0f = _per_link("chain.x0", list(x0), len(x0))
        object.__setattr__(self, "x0", x0f * n if len(x0f) == NX else x0f)
        for key, size in zip(UNIT_KEYS, (NX, NU, NY)):
            object.__setattr__(self, key, as_units(f"chain.{key}", getattr(self, key), size))

    def as_config(self) -> dict:
        """The config table of this chain, per-link values collapsed to one where all agree.

        So a config read back with another ``n_links`` (``rdlmpc run --agents 8``) broadcasts.
        """
        out: dict = {"n_links": self.n_links}
        for name in ("J_L", "K_s", "B_L", "coupling", "uncertainty", "u_max"):
            v = getattr(self, name)
            out[name] = v[0] if len(set(v)) == 1 else list(v)
        x0 = list(self.x0)
        out["x0"] = x0[:NX] if x0 == x0[:NX] * self.n_links else x0
        out["M"], out["R"] = self.M, self.R
        out.update({key: list(getattr(self, key)) for key in UNIT_KEYS})
        return out

    def with_count(self, n: int) -> "ChainSpec":
        """The same chain with ``n`` links (per-link values that agree are broadcast; others must fit ``n``)."""
        return ChainSpec(**{**self.as_config(), "n_links": n})

    def system(self) -> System:
        """The chain as a continuous-time :class:`~rdlmpc.plant.system.System`.

        Link ``i`` is agent ``link<i>``, with two vertices ``alpha_i = -1, +1`` of ``A_ii``, and a
        coupling ``j -> i`` for each neighbour ``j = i +- 1``.
        """
        agents = []
        for i in range(self.n_links):
            agents.append(
                Agent(
                    name=f"link{i}",
                    A=(self.A_ii(i, -1.0), self.A_ii(i, 1.0)),
                    B=self.B_i(i),
                    C=C_LINK,
                    M=self.M * np.eye(NX),
                    R=self.R * np.eye(NU),
                    u_max=[self.u_max[i]],
                    x0=list(self.x0[NX * i : NX * i + NX]),
                    state_names=STATE_NAMES,
                    input_names=INPUT_NAMES,
                    state_units=self.state_units,
                    input_units=self.input_units,
                    output_units=self.output_units,
                )
            )
        couplings = [
            Coupling(src=f"link{j}", dst=f"link{i}", A=self.A_ij(i, j))
            for i in range(self.n_links)
            for j in self.neighbours(i)
        ]
        return System(agents=tuple(agents), couplings=tuple(couplings), time="continuous", name="chain")

    # -- structure -------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return NX * self.n_links

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Neighbours of link ``i`` in the chain (``i-1`` and ``i+1`` where they exist)."""
        return tuple(j for j in (i - 1, i + 1) if 0 <= j < self.n_links)

    def x0_vector(self) -> Array:
        return np.array(self.x0, dtype=float)

    # -- continuous-time matrices ---------------------------------------------
    def A_ii(self, i: int, alpha_i: float = 0.0) -> Array:
        """Continuous ``A_ii(alpha_i)`` of eq. 37."""
        J, K, Bl, d = self.J_L[i], self.K_s[i], self.B_L[i], self.uncertainty[i]
        return np.array([[0.0, 1.0 + d * alpha_i], [-K / J, -Bl / J]])

    def B_i(self, i: int) -> Array:
        return np.array([[0.0], [1.0 / self.J_L[i]]])

    def A_ij(self, i: int, j: int) -> Array:
        """Continuous coupling block (zero unless ``j`` is a neighbour of ``i``)."""
        if j not in self.neighbours(i):
            return np.zeros((NX, NX))
        return self.coupling[i] * np.array([[0.0, 0.0], [1.0, 0.0]])

    def continuous(self, alpha: Array | None = None) -> tuple[Array, Array]:
        """Whole-chain continuous ``(A(alpha), B)``, ``2N x 2N`` and ``2N x N``."""
        n = self.n_links
        alpha = np.zeros(n) if alpha is None else np.asarray(alpha, dtype=float)
        A = np.zeros((NX * n, NX * n))
        B = np.zeros((NX * n, NU * n))
        for i in range(n):
            s = slice(NX * i, NX * i + NX)
            A[s, s] = self.A_ii(i, float(alpha[i]))
            for j in self.neighbours(i):
                A[s, NX * j : NX * j + NX] = self.A_ij(i, j)
            B[s, NU * i : NU * i + NU] = self.B_i(i)
        return A, B

    def output_matrix(self) -> Array:
        """Whole-chain ``C = blockdiag(C_i)``."""
        return np.kron(np.eye(self.n_links), C_LINK)


def true_step(spec: ChainSpec, x: Array, u: Array, alpha: Array, Ts: float) -> Array:
    """Integrate the continuous chain exactly over one sample with ``alpha`` and ``u`` held."""
    A, B = spec.continuous(alpha)
    Phi, Gam = zoh(A, B, Ts)
    return Phi @ x + Gam @ u


__all__ = ["C_LINK", "ChainSpec", "NU", "NX", "NY", "true_step"]
