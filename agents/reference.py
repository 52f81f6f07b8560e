"""The closed loop in one process: plant, agents and controllers stepping in lockstep.

This is the reference the multi-process runtime must reproduce exactly (same seed, same
order of operations per agent), and what the unit tests and benchmarks drive. It is not the
product's main job: ``rdlmpc run`` runs every agent as its own process over Zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..plant.model import Array, ChainSpec, discretise
from ..plant.plant import ChainPlant
from ..plant.uncertainty import AlphaSignal, NoiseSpec
from .base import Certificate
from .compiled import ProblemCache
from .methods import MethodParams, central_agent, check_method, link_agent


@dataclass(frozen=True)
class Scenario:
    """What is simulated: the chain, ``Ts``, ``alpha(t)``, the noise, the length and the seed."""

    chain: ChainSpec = field(default_factory=ChainSpec)
    Ts: float = 0.1
    uncertainty: AlphaSignal = field(default_factory=AlphaSignal)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    duration: float = 20.0
    seed: int = 0

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration / self.Ts))


@dataclass
class Trajectory:
    """A closed-loop run: true states ``x`` ``(T + 1, 2N)``, inputs ``u`` ``(T, N)``, ``alpha`` ``(T, N)``."""

    x: Array
    u: Array
    alpha: Array
    y: Array
    certificates: list[list[Certificate | None]]
    solve_time: Array

    def stage_costs(self, M: float = 1.0, R: float = 1.0) -> Array:
        """``sum_i x_i(k)' M x_i(k) + u_i(k)' R u_i(k)`` for each ``k < T`` (eq. 14 without the l1 term)."""
        return M * np.sum(self.x[:-1] ** 2, axis=1) + R * np.sum(self.u**2, axis=1)

    def cost(self, M: float = 1.0, R: float = 1.0) -> float:
        """The run's cost ``J = sum_k sum_i (x' M x + u' R u)`` on the true state."""
        return float(self.stage_costs(M, R).sum())


def simulate(scenario: Scenario, method: str, params: MethodParams = MethodParams()) -> Trajectory:
    """Run ``method`` on ``scenario`` in one process; deterministic for a given seed."""
    check_method(method)
    chain = discretise(scenario.chain, scenario.Ts)
    plant = ChainPlant(scenario.chain, scenario.Ts, scenario.uncertainty, scenario.noise,
                       scenario.n_ticks, scenario.seed)
    N, T = scenario.chain.n_links, scenario.n_ticks
    u_hist = np.zeros((T, N))
    y_hist = np.zeros((T, N))
    certs: list[list[Certificate | None]] = []
    times = np.zeros((T, N))
    if method == "c-mpc":
        central = central_agent(chain, scenario.noise, params)
        central.warm_up()  # exactly as the node does before it is ready
        for k in range(T):
            y = plant.measure()
            d = central.decide(k, y)
            u = plant.apply(d.u)
            u_hist[k], y_hist[k] = u, y
            certs.append([d.certificate])
            times[k, :] = d.certificate.solve_time if d.certificate else 0.0
    else:
        cache = ProblemCache()  # agents of the same shape share one compiled problem
        agents = [link_agent(method, chain, i, scenario.noise, params, cache) for i in range(N)]
        for a in agents:
            a.warm_up()  # exactly as the node does before it is ready
        for k in range(T):
            y = plant.measure()
            out = [a.measure(k, y[i : i + 1]) for i, a in enumerate(agents)]
            decisions = [a.decide({j: out[j] for j in a.neighbours}) for a in agents]
            u = plant.apply(np.concatenate([d.u for d in decisions]))
            u_hist[k], y_hist[k] = u, y
            certs.append([d.certificate for d in decisions])
            times[k] = [d.certificate.solve_time if d.certificate else 0.0 for d in decisions]
    return Trajectory(x=plant.history(), u=u_hist, alpha=plant.disturbances.alpha[:T], y=y_hist,
                      certificates=certs, solve_time=times)


__all__ = ["Scenario", "Trajectory", "simulate"]
