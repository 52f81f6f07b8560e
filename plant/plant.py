"""The true plant: state, ``lambda(t)``, noise, and exact integration of the coupled system.

Pure code; the plant node wraps it. Its contract per tick ``k``: :meth:`SystemPlant.measure`
returns ``y(k) = C x(k) + v(k)``, then :meth:`SystemPlant.apply` takes the inputs, saturates them
to the bounds (the plant never applies an input outside them), advances the true dynamics with
``lambda(k)`` held over the sample (the exact ZOH of the whole continuous system, or the
discrete matrices at those weights), adds the process noise ``w(k)`` and moves to ``k + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .discrete import discretise
from .model import ChainSpec
from .system import System
from .topology import Topology, in_force, initial
from .uncertainty import Disturbances, NoiseSpec, UncertaintySpec, realise
from .validate import Array

#: Distinct weight vectors whose exponentials are kept (a piecewise-constant lambda repeats).
_CACHE_SIZE = 256


class SystemPlant:
    """The true system over ``n_ticks`` samples, realised from ``seed``."""

    def __init__(
        self, system: System, Ts: float, signal: UncertaintySpec, noise: NoiseSpec, n_ticks: int, seed: int
    ) -> None:
        if hasattr(system, "system") and not isinstance(system, System):  # a generator such as ChainSpec
            system = system.system()
        self.system, self.Ts = system, Ts
        self.discrete = discretise(system, Ts)
        self.disturbances: Disturbances = realise(system, signal, noise, n_ticks, Ts, seed)
        self.n_ticks = n_ticks
        self.k = 0
        self.x = system.x0_vector()
        self.C = system.output_matrix()
        self.u_max = system.u_max_vector()
        self._cache: dict[bytes, tuple[Array, Array]] = {}
        self._absent: Array | None = None
        self._xs: list[Array] = []
        self._weights = _stacked_weights(system)
        #: the topology in force (plug and play): an absent agent has no dynamics, its state held at zero
        self.topology = initial(system)
        if len(self.topology.present) < system.n_agents or len(self.topology.couplings) < len(system.couplings):
            self.switch(self.topology)
        self._xs = [self.x.copy()]

    def switch(self, topo: Topology, joiner: int | None = None, x_join: Array | None = None) -> None:
        """From this tick on, the dynamics of the system in force under ``topo`` (:mod:`~rdlmpc.plant.topology`);
        ``joiner``'s state set to ``x_join`` as it joins. The current state ``x(k)`` came from the old dynamics:
        the change applies to the step from ``k`` to ``k + 1`` on (docs/modelling.md)."""
        self.topology = topo
        self.discrete = discretise(in_force(self.system, topo), self.Ts)
        self._cache.clear()
        self._absent = np.zeros(self.system.n_states, dtype=bool)
        self._absent_u = np.zeros(self.system.n_inputs, dtype=bool)
        for i, (sl, su) in enumerate(zip(self.system.state_slices, self.system.input_slices)):
            self._absent[sl] = self._absent_u[su] = i not in topo.present
        if joiner is not None:
            self.x[self.system.state_slices[joiner]] = self.system.agents[joiner].x0 if x_join is None else x_join
        self.x[self._absent] = 0.0
        if self._xs:
            self._xs[-1] = self.x.copy()

    @property
    def done(self) -> bool:
        return self.k >= self.n_ticks

    def weights(self) -> Array:
        """``lambda(k)``, flattened per agent (``system.weight_slices``)."""
        return self.disturbances.weights[min(self.k, self.n_ticks - 1)]

    def measure(self) -> Array:
        """``y(k)``, shape ``(n_outputs,)``."""
        return self.C @ self.x + self.disturbances.v[self.k]

    def prepare(self) -> tuple[Array, Array]:
        """The step's dynamics ``(Phi, Gamma)`` at ``lambda(k)``, made now if not yet (what :meth:`apply` uses):
        the plant node asks for them while it waits for the inputs, so a new ``lambda`` (the exact ZOH of the
        whole system) is not computed between the last input and the next measurement."""
        lam = self.disturbances.weights[self.k]
        key = lam.tobytes()
        found = self._cache.get(key)
        if found is None:
            if len(self._cache) > _CACHE_SIZE:
                self._cache.clear()
            found = self._cache[key] = self.discrete.whole_at(lam)
        return found

    def apply(self, u: Array) -> Array:
        """Saturate ``u(k)``, integrate to ``k + 1``; returns the input actually applied."""
        if self.done:
            raise RuntimeError(f"SystemPlant.apply: the run has {self.n_ticks} ticks; tick {self.k} is past its end")
        u = np.clip(np.where(np.isfinite(u), u, 0.0), -self.u_max, self.u_max)
        if self._absent is not None:  # an absent agent has no input (nor any dynamics)
            u = np.where(self._absent_u, 0.0, u)
        Phi, Gam = self.prepare()
        self.x = Phi @ self.x + Gam @ u + self.disturbances.w[self.k]
        if self._absent is not None:
            self.x[self._absent] = 0.0
        self.k += 1
        self._xs.append(self.x.copy())
        return u

    def stage_cost(self, x: Array, u: Array) -> float:
        """:meth:`System.stage_cost` at one tick, bit for bit: with agents all of one size, every agent's in one
        call (the same sums of products per agent, then the same sum over agents; tests/test_plant.py)."""
        if self._weights is None:
            return self.system.stage_cost(x, u)
        M, R = self._weights
        N = M.shape[0]
        xs, us = x.reshape(N, -1), u.reshape(N, -1)
        return float((np.einsum("ai,aij,aj->a", xs, M, xs) + np.einsum("ai,aij,aj->a", us, R, us)).sum())

    def history(self) -> Array:
        """True states ``x(0 .. k)``, shape ``(k + 1, n_states)``."""
        return np.array(self._xs)


def _stacked_weights(system: System) -> tuple[Array, Array] | None:
    """Every agent's ``M_i`` and ``R_i`` stacked, ``(N, n, n)`` and ``(N, m, m)``, if all agents have one ``n`` and
    one ``m``; else None."""
    agents = system.agents
    if len({a.M.shape for a in agents}) != 1 or len({a.R.shape for a in agents}) != 1:
        return None
    return np.stack([a.M for a in agents]).astype(float), np.stack([a.R for a in agents]).astype(float)


def as_system(system: Any) -> System:
    """A :class:`System`, or a generator of one (``ChainSpec``, the case studies), as a System."""
    if isinstance(system, System):
        return system
    if hasattr(system, "system"):
        return system.system()
    raise TypeError(f"expected a System or a generator with .system(), got {type(system).__name__}")


@dataclass(frozen=True)
class Scenario:
    """What is simulated: the system (or a generator), ``Ts``, ``lambda(t)``, the noise, the length, the seed."""

    system: Any = field(default_factory=ChainSpec)
    Ts: float = 0.1
    uncertainty: UncertaintySpec = field(default_factory=UncertaintySpec)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    duration: float = 20.0
    seed: int = 0
    #: the changes of the topology scheduled in the run (``[[event]]``, :mod:`~rdlmpc.plant.topology`)
    events: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "system", as_system(self.system))

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration / self.Ts))


__all__ = ["Scenario", "SystemPlant", "as_system"]
