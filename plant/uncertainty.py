"""The true plant's uncertainty ``lambda_i(t)`` and the process / measurement noise, all seeded.

Agent ``i``'s true matrices at tick ``k`` are ``sum_l lambda_il(k) [A_ii^l B_i^l A_ij^l]`` with
convex weights ``lambda_i(k)`` over its ``L_i`` vertices (:mod:`~rdlmpc.plant.system`). The
paper gives no ``alpha(t)`` and no noise (math notes, section 1): these are our assumptions,
each a configuration value. A whole run's realisation is drawn up front from one seed, so
every method compared on that seed sees the same ``lambda(t)``, ``w`` and ``v``, whatever its
controller does and however its processes are scheduled.

For a two-vertex agent the weights are written through the paper's parameter
``alpha in [-1, 1]``: ``lambda = ((1 - alpha) / 2, (1 + alpha) / 2)``, so ``alpha = -1`` is the
first vertex and ``+1`` the second (the chain's ``alpha_i`` of eq. 38 exactly, since its
matrices are affine in ``alpha``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .validate import Array, ConfigError, as_covariance, check_keys, integer

if TYPE_CHECKING:  # annotations only: the system module imports this one
    from .system import Agent, System

UNCERTAINTY_KINDS = ("constant", "random", "sinusoid", "switching")
#: Tolerance of "the weights sum to one".
WEIGHT_SUM_TOL = 1e-9
#: Salt of the per-agent streams (agents with their own signal, or with more than two vertices),
#: so they are independent of the run's three shared streams.
_AGENT_STREAM = 0x5EED


def weights_from_alpha(alpha: Array) -> Array:
    """Two-vertex weights of ``alpha in [-1, 1]``: ``((1 - alpha) / 2, (1 + alpha) / 2)``, last axis."""
    alpha = np.asarray(alpha, dtype=float)
    return np.stack([0.5 * (1.0 - alpha), 0.5 * (1.0 + alpha)], axis=-1)


@dataclass(frozen=True)
class UncertaintySpec:
    """A family of ``lambda_i(t)`` signals.

    Parameters
    ----------
    kind : str
        The signal: ``constant``, ``random``, ``sinusoid`` or ``switching``.
        ``constant``: fixed weights (``weights``, or ``value`` for two-vertex agents).
        ``random``: seeded piecewise-constant, uniform on the simplex, redrawn every ``hold`` ticks.
        ``sinusoid``: ``alpha = amplitude * sin(2 pi t / period + phase_i)`` for two vertices; with
        ``L > 2``, ``lambda_l = (1 - amplitude * sin(2 pi t / period + phase_i - 2 pi l / L)) / L``.
        ``switching``: a seeded vertex, redrawn every ``hold`` ticks (``hold = 1``: every sample,
        the worst case for a controller that assumes a slowly varying parameter).
    value : float
        ``constant``, two-vertex agents: ``alpha`` [-] in ``[-1, 1]`` (0: the centre).
    weights : tuple of float, optional
        ``constant``: the weights themselves [-] (``>= 0``, sum 1), for every agent with that many
        vertices; an agent with another count needs its own ``[agent.uncertainty]``.
    vertex : int, optional
        ``constant``: every agent at this one vertex (Python indexing: ``-1`` is each agent's last,
        the chain's ``alpha = +1``), whatever its vertex count.
    hold : int
        Ticks between redraws for ``random`` and ``switching`` [ticks].
    period : float
        ``sinusoid``: period [s].
    amplitude : float
        ``sinusoid``: amplitude [-] in ``[0, 1]``.
    """

    kind: str = "random"
    value: float = 0.0
    weights: tuple[float, ...] | None = None
    vertex: int | None = None
    hold: int = 20
    period: float = 10.0
    amplitude: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in UNCERTAINTY_KINDS:
            raise ConfigError(f"uncertainty.kind: expected one of {list(UNCERTAINTY_KINDS)}, got {self.kind!r}")
        if not -1.0 <= self.value <= 1.0:
            raise ConfigError(f"uncertainty.value: alpha must lie in [-1, 1], got {self.value}")
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=float)
            if w.ndim != 1 or w.size < 1 or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ConfigError(f"uncertainty.weights: expected a list of numbers >= 0, got {list(self.weights)!r}")
            if abs(float(w.sum()) - 1.0) > WEIGHT_SUM_TOL:
                raise ConfigError(f"uncertainty.weights: must sum to 1, got {float(w.sum()):.12g}")
            object.__setattr__(self, "weights", tuple(float(v) for v in w))
        if self.vertex is not None:
            integer("uncertainty.vertex", self.vertex, note="a vertex index")
        if self.vertex is not None and self.weights is not None:
            raise ConfigError("uncertainty.vertex: give weights or a vertex, not both")
        integer("uncertainty.hold", self.hold, 1)
        if not self.period > 0:
            raise ConfigError(f"uncertainty.period: must be > 0 s, got {self.period}")
        if not 0.0 <= self.amplitude <= 1.0:
            raise ConfigError(f"uncertainty.amplitude: must lie in [0, 1], got {self.amplitude}")

    @classmethod
    def from_table(cls, where: str, table: Any) -> "UncertaintySpec":
        kw = dict(check_keys(where, table, ("kind", "value", "weights", "vertex", "hold", "period", "amplitude")))
        if "weights" in kw:
            if not isinstance(kw["weights"], list):
                raise ConfigError(f"{where}.weights: expected a list of numbers")
            kw["weights"] = tuple(kw["weights"])
        try:
            return cls(**kw)
        except ConfigError as exc:
            raise ConfigError(str(exc).replace("uncertainty.", f"{where}.", 1)) from None
        except TypeError as exc:
            raise ConfigError(f"{where}: {exc}") from None

    def as_config(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": self.kind,
            "value": self.value,
            "hold": self.hold,
            "period": self.period,
            "amplitude": self.amplitude,
        }
        if self.weights is not None:
            out["weights"] = list(self.weights)
        if self.vertex is not None:
            out["vertex"] = self.vertex
        return out

    # -- realisation ------------------------------------------------------------------------
    def constant_weights(self, L: int, where: str = "uncertainty") -> Array:
        if self.vertex is not None:
            if not -L <= self.vertex < L:
                raise ConfigError(f"{where}.vertex: {self.vertex} is not a vertex of an agent with {L} vertices")
            return np.eye(L)[self.vertex]
        if self.weights is not None:
            if len(self.weights) == L:
                return np.array(self.weights)
            if L == 1:
                return np.ones(1)
            raise ConfigError(
                f"{where}.weights: {len(self.weights)} weights given, but an agent has {L} vertices; "
                "give that agent its own [agent.uncertainty]"
            )
        if L == 2:
            return weights_from_alpha(self.value)
        if self.value != 0.0 and L > 1:
            raise ConfigError(
                f"{where}.value: alpha applies to two-vertex agents; an agent has {L} vertices: give weights instead"
            )
        return np.full(L, 1.0 / L)

    def realise_agent(
        self, L: int, n_ticks: int, Ts: float, rng: np.random.Generator, where: str = "uncertainty"
    ) -> Array:
        """One agent's weights alone, ``(n_ticks, L)``, from its own stream."""
        if self.kind == "constant":
            return np.tile(self.constant_weights(L, where), (n_ticks, 1))
        if L == 1:
            return np.ones((n_ticks, 1))
        n_draws = -(-n_ticks // self.hold)
        if self.kind == "sinusoid":
            phase = rng.uniform(0.0, 2.0 * np.pi)
            return self._sinusoid(L, n_ticks, Ts, phase)
        if self.kind == "random":
            draws = rng.dirichlet(np.ones(L), size=n_draws)
        else:
            draws = np.eye(L)[rng.integers(0, L, size=n_draws)]
        return np.repeat(draws, self.hold, axis=0)[:n_ticks]

    def _sinusoid(self, L: int, n_ticks: int, Ts: float, phase: float) -> Array:
        theta = 2.0 * np.pi * (np.arange(n_ticks) * Ts) / self.period + phase
        if L == 2:
            return weights_from_alpha(self.amplitude * np.sin(theta))
        shift = 2.0 * np.pi * np.arange(L) / L
        return (1.0 - self.amplitude * np.sin(theta[:, None] - shift[None, :])) / L


@dataclass(frozen=True)
class NoiseSpec:
    """The run's default process and measurement noise (white, Gaussian, seeded).

    An agent's own ``process_noise`` / ``measurement_noise`` takes precedence
    (:func:`noise_of`). Each value is a variance (times ``I``), a list of variances (a diagonal)
    or a matrix, checked against each agent's ``n_x`` and ``n_y`` where it is used.

    Parameters
    ----------
    process : float, list or matrix
        Variance ``Q_w`` of the process noise, eq. 26 (``E_i = I``) [state^2].
    measurement : float, list or matrix
        Variance ``R_v`` of the measurement noise, eq. 27 [output^2].
    """

    process: float | tuple = 1e-6
    measurement: float | tuple = 1e-6

    def __post_init__(self) -> None:
        for key in ("process", "measurement"):
            v = getattr(self, key)
            arr = np.asarray(v, dtype=float) if not isinstance(v, bool) else None
            if arr is None or arr.ndim > 2 or not np.all(np.isfinite(arr)):
                raise ConfigError(f"noise.{key}: expected a variance, a list of variances or a matrix, got {v!r}")
            if arr.ndim == 0 and arr < 0:
                raise ConfigError(f"noise.{key}: a variance must be >= 0, got {float(arr)}")
            if arr.ndim == 1 and np.any(arr < 0):
                raise ConfigError(f"noise.{key}: variances must be >= 0, got {arr.tolist()}")
            if arr.ndim == 2:
                as_covariance(f"noise.{key}", arr, arr.shape[0])


def noise_of(agent: Agent, noise: NoiseSpec) -> tuple[Array, Array]:
    """``(Q_w, R_v)`` of ``agent``: its own covariances, else the run's ``[noise]`` at its dimensions."""
    Qw = (
        agent.process_noise
        if agent.process_noise is not None
        else as_covariance(f"noise.process (agent {agent.name!r}, n_x = {agent.n_x})", noise.process, agent.n_x)
    )
    Rv = (
        agent.measurement_noise
        if agent.measurement_noise is not None
        else as_covariance(f"noise.measurement (agent {agent.name!r}, n_y = {agent.n_y})", noise.measurement, agent.n_y)
    )
    return np.asarray(Qw), np.asarray(Rv)


@dataclass(frozen=True)
class Disturbances:
    """One run's realisation: weights ``(T, W)``, ``w`` ``(T, n_states)``, ``v`` ``(T + 1, n_outputs)``.

    ``weights[k, system.weight_slices[i]]`` is ``lambda_i(k)``.
    """

    weights: Array
    w: Array
    v: Array


def check_uncertainty(system: System, signal: UncertaintySpec) -> None:
    """Raise the config error a realisation would, without drawing anything."""
    for a in system.agents:
        spec = a.uncertainty or signal
        where = f"agent[{a.name!r}].uncertainty" if a.uncertainty is not None else "uncertainty"
        if spec.kind == "constant":
            spec.constant_weights(a.n_vertices, where)


def realise(
    system: System, signal: UncertaintySpec, noise: NoiseSpec, n_ticks: int, Ts: float, seed: int
) -> Disturbances:
    """Draw a whole run from ``seed``: independent streams for the weights, ``w`` and ``v``.

    Two-vertex agents on the run's signal share one draw per tick of ``alpha`` (one column
    each); an agent with its own signal, or with more than two vertices, draws from a stream of
    its own (seeded by ``seed`` and its index).
    """
    check_uncertainty(system, signal)
    N = system.n_agents
    ss = np.random.SeedSequence(int(seed))
    ra, rw, rv = (np.random.default_rng(s) for s in ss.spawn(3))
    shared = _shared_draws(signal, N, n_ticks, Ts, ra)
    parts = []
    for i, a in enumerate(system.agents):
        L = a.n_vertices
        if a.uncertainty is None and L == 2 and shared is not None:
            parts.append(weights_from_alpha(shared[:, i]))
        elif a.uncertainty is None and signal.kind == "constant":
            parts.append(np.tile(signal.constant_weights(L), (n_ticks, 1)))
        else:
            spec = a.uncertainty or signal
            own = np.random.default_rng([int(seed), _AGENT_STREAM, i])
            parts.append(spec.realise_agent(L, n_ticks, Ts, own, f"agent[{a.name!r}].uncertainty"))
    weights = np.hstack(parts) if parts else np.zeros((n_ticks, 0))
    w = rw.standard_normal((n_ticks, system.n_states))
    v = rv.standard_normal((n_ticks + 1, system.n_outputs))
    for a, sx, sy in zip(system.agents, system.state_slices, system.output_slices):
        Qw, Rv = noise_of(a, noise)
        w[:, sx] = w[:, sx] @ _sqrt_psd(Qw).T
        v[:, sy] = v[:, sy] @ _sqrt_psd(Rv).T
    return Disturbances(weights=weights, w=w, v=v)


def _shared_draws(signal: UncertaintySpec, N: int, n_ticks: int, Ts: float, rng: np.random.Generator) -> Array | None:
    """``alpha`` ``(T, N)`` of the run's signal, one column per agent (used by its two-vertex agents)."""
    if signal.kind == "constant":
        return None
    if signal.kind == "sinusoid":
        phase = rng.uniform(0.0, 2.0 * np.pi, size=N)
        t = np.arange(n_ticks)[:, None] * Ts
        return signal.amplitude * np.sin(2.0 * np.pi * t / signal.period + phase[None, :])
    n_draws = -(-n_ticks // signal.hold)
    if signal.kind == "random":
        draws = rng.uniform(-1.0, 1.0, size=(n_draws, N))
    else:
        draws = rng.choice(np.array([-1.0, 1.0]), size=(n_draws, N))
    return np.repeat(draws, signal.hold, axis=0)[:n_ticks]


def _sqrt_psd(S: Array) -> Array:
    # A symmetric square root, since a semidefinite covariance (e.g. noise on the rate only) has no Cholesky factor.
    if S.shape == (1, 1):
        return np.sqrt(np.maximum(S, 0.0))
    lam, vec = np.linalg.eigh(S)
    return vec * np.sqrt(np.clip(lam, 0.0, None))


__all__ = [
    "Disturbances",
    "NoiseSpec",
    "UNCERTAINTY_KINDS",
    "UncertaintySpec",
    "check_uncertainty",
    "noise_of",
    "realise",
    "weights_from_alpha",
]
