"""What the generated cases (:mod:`~rdlmpc.plant.cases`) share: the checks of their tables, the
:class:`Generator` base (the table, the table back, an agent with the generator's weights and units), and
:class:`Formation`, the planar spring-damper network the grid and the ring are built on.

Pure code: numpy only (besides :mod:`.system`).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numpy as np

from .system import UNIT_KEYS, Agent, Coupling, System, as_units
from .validate import Array, ConfigError, nonnegative, number, positive


def fraction(where: str, value: Any) -> float:
    """A relative uncertainty ``delta`` in ``[0, 1)`` (a mass or drag of ``x (1 +- delta)`` stays > 0)."""
    v = number(where, value)
    if not 0.0 <= v < 1.0:
        raise ConfigError(f"{where}: relative uncertainty must lie in [0, 1), got {v}")
    return v


def _pattern(where: str, value: Any, what: str, *, positive: bool = True) -> tuple[float, ...]:
    """A scalar (every agent) or a list (a pattern cycled over the agents: agent ``i`` gets ``[i mod len]``)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        values: tuple[Any, ...] = (value,)
    elif isinstance(value, (list, tuple)) and len(value) > 0:
        values = tuple(value)
    else:
        raise ConfigError(f"{where}: expected a number or a non-empty list of numbers, got {value!r}")
    out = tuple(number(f"{where}[{k}]", v) for k, v in enumerate(values))
    if positive and min(out) <= 0:
        raise ConfigError(f"{where}: {what} must be > 0, got {list(out)}")
    return out


def _weights(where: str, value: Any, size: int) -> tuple[float, ...]:
    """Diagonal of a PSD state weight: a scalar (broadcast) or ``size`` numbers >= 0, not all zero."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value,) * size
    if not isinstance(value, (list, tuple)) or len(value) != size:
        raise ConfigError(f"{where}: expected a number or {size} numbers (the diagonal), got {value!r}")
    out = tuple(number(f"{where}[{k}]", v) for k, v in enumerate(value))
    if min(out) < 0 or max(out) <= 0:
        raise ConfigError(f"{where}: diagonal weights must be >= 0 and not all zero, got {list(out)}")
    return out


def x0_pattern(where: str, value: Any, nx: int) -> tuple[float, ...]:
    """``nx`` values (every agent) or ``k nx`` values (a pattern of ``k`` agents, cycled)."""
    if not isinstance(value, (list, tuple)) or len(value) == 0 or len(value) % nx:
        raise ConfigError(f"{where}: expected a multiple of {nx} values ({nx} per agent, cycled), got {value!r}")
    return tuple(number(f"{where}[{k}]", v) for k, v in enumerate(value))


def cycled(pattern: tuple[float, ...], i: int) -> float:
    return pattern[i % len(pattern)]


def _scalar_or_list(values: tuple[float, ...]) -> float | list[float]:
    return values[0] if len(values) == 1 else list(values)


def _second_order(K: Array, D: Array, m: float) -> Array:
    """``[[0, I], [-K/m, -D/m]]`` for a planar body of mass ``m`` (state ``[p, v]``, 2 + 2)."""
    A = np.zeros((4, 4))
    A[0:2, 2:4] = np.eye(2)
    A[2:4, 0:2] = -K / m
    A[2:4, 2:4] = -D / m
    return A


def _pull(K: Array, D: Array, m: float) -> Array:
    """Coupling block ``[[0, 0], [K/m, D/m]]``: the neighbour's position and velocity pull this body."""
    A = np.zeros((4, 4))
    A[2:4, 0:2] = K / m
    A[2:4, 2:4] = D / m
    return A


#: The checks the generators share, by field: ``(where, value, spec) -> the value held``.
_SHARED_CHECKS = {
    "mass": lambda where, v, spec: _pattern(where, v, "mass"),
    "mass_uncertainty": lambda where, v, spec: fraction(where, v),
    "damping": lambda where, v, spec: nonnegative(where, v, "damping"),
    "u_max": lambda where, v, spec: positive(where, v, "the input bound"),
    "displacement": lambda where, v, spec: nonnegative(where, v, "the displacement"),
    "M": lambda where, v, spec: _weights(where, v, spec.NX),
    "R": lambda where, v, spec: positive(where, v, "the input weight"),
}


class Generator:
    """What the three generators share: their table, the shared checks, the table back, an agent."""

    TABLE: str  # the config table, e.g. "grid"
    NX: int
    NU: int
    #: Fields given as a number or a pattern cycled over the agents, written back as given.
    PATTERNS = ("mass",)

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # a frozen dataclass, normalised in __post_init__

    def _check(self, *names: str) -> None:
        """The shared checks of ``names``, in that order (the first wrong field is the one named)."""
        for name in names:
            self._set(name, _SHARED_CHECKS[name](f"{self.TABLE}.{name}", getattr(self, name), self))

    def as_config(self) -> dict:
        """The config table (patterns as given, so another count cycles them), in field order."""
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]  # every subclass is a dataclass
            v = getattr(self, f.name)
            out[f.name] = _scalar_or_list(v) if f.name in self.PATTERNS else list(v) if isinstance(v, tuple) else v
        return out

    def _check_units(self) -> None:
        """``state_units``, ``input_units``, ``output_units``: one string for all, or one per entry."""
        for key, size in zip(UNIT_KEYS, (self.NX, self.NU, self.NY)):
            self._set(key, as_units(f"{self.TABLE}.{key}", getattr(self, key), size))

    def _agent(
        self,
        name: str,
        A: tuple[Array, ...],
        B: tuple[Array, ...],
        x0: list[float],
        *,
        C: Array,
        state_names: tuple[str, ...],
        input_names: tuple[str, ...],
    ) -> Agent:
        """An agent with this generator's weights ``diag(M)``, ``R I``, bound ``u_max`` on every input, and units."""
        return Agent(
            name=name,
            A=A,
            B=B,
            C=C,
            M=np.diag(self.M),
            R=self.R * np.eye(self.NU),  # type: ignore[attr-defined]
            u_max=[self.u_max] * self.NU,
            x0=x0,
            state_names=state_names,  # type: ignore[attr-defined]
            input_names=input_names,
            **{key: getattr(self, key) for key in UNIT_KEYS},
        )


PLANAR_STATES = ("px", "py", "vx", "vy")
#: Positions are measured (e.g. by a motion-capture system or UWB), velocities estimated.
C_POSITION = np.hstack([np.eye(2), np.zeros((2, 2))])


class Formation(Generator):
    """What the grid and the ring share: planar bodies (state ``[px, py, vx, vy]``, positions
    measured) tied to their neighbours by spring-dampers acting along a 2 x 2 matrix ``E_kj``
    (:meth:`link`: ``I`` on the grid, the chord's ``e e'`` on the ring)::

        m p'' = G_k u - D_k p' - sum_j E_kj [stiffness (p - p_j) + damping (p' - p_j')]

    with the body's own damping ``D_k`` at the vertex (:meth:`own_damping`) and its input matrix
    (:meth:`B_i`). A vertex is a tuple whose first entry is the mass (:meth:`vertex_params`).
    """

    INPUTS: tuple[str, str]
    NX = 4  # [px, py, vx, vy]
    NU = 2  # a planar force, in two components
    NY = 2  # the position

    def link(self, k: int, j: int) -> Array:
        raise NotImplementedError

    def own_damping(self, k: int, *vertex: float) -> Array:
        raise NotImplementedError

    def B_i(self, k: int, m: float) -> Array:
        raise NotImplementedError

    def vertex_params(self, k: int) -> tuple[tuple[float, ...], ...]:
        raise NotImplementedError

    def agent_name(self, k: int) -> str:
        raise NotImplementedError

    # -- continuous-time matrices at a vertex ---------------------------------------------------
    def A_ii(self, k: int, *vertex: float) -> Array:
        K = np.zeros((2, 2))
        for j in self.neighbours(k):  # type: ignore[attr-defined]
            K += self.link(k, j)
        return _second_order(
            self.stiffness * K,
            self.own_damping(k, *vertex) + self.damping * K,  # type: ignore[attr-defined]
            vertex[0],
        )

    def A_ij(self, k: int, j: int, m: float) -> Array:
        if j not in self.neighbours(k):  # type: ignore[attr-defined]
            return np.zeros((self.NX, self.NX))
        E = self.link(k, j)
        return _pull(self.stiffness * E, self.damping * E, m)  # type: ignore[attr-defined]

    def system(self) -> System:
        agents, couplings = [], []
        for k in range(self.n_agents):  # type: ignore[attr-defined]
            vs = self.vertex_params(k)
            agents.append(
                self._agent(
                    self.agent_name(k),
                    tuple(self.A_ii(k, *v) for v in vs),
                    tuple(self.B_i(k, v[0]) for v in vs),
                    self.x0_of(k),
                    C=C_POSITION,  # type: ignore[attr-defined]
                    state_names=PLANAR_STATES,
                    input_names=self.INPUTS,
                )
            )
            for j in self.neighbours(k):  # type: ignore[attr-defined]
                couplings.append(
                    Coupling(src=self.agent_name(j), dst=self.agent_name(k), A=tuple(self.A_ij(k, j, v[0]) for v in vs))
                )
        return System(agents=tuple(agents), couplings=tuple(couplings), time="continuous", name=self.TABLE)
