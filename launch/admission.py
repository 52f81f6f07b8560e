"""Admission of a real-time run: can this machine keep the period?

Before a real-time run the launcher estimates the CPU one tick needs and compares it with what
the machine's cores give per tick (:func:`admit`):

* the controllers' maths, measured here: a few agents of the system (the first, a middle one,
  the last: a generator's agents share their shapes) are built exactly as the nodes build
  them (compiled problems from the disk cache), warmed up, and stepped :data:`PROBE_TICKS`
  times; their median CPU time per step (``time.process_time``) times the number of agents
  (C-MPC: its one step);
* plus what a tick costs besides the maths, per agent (its messages, its share of the
  recorder's and the router's work) and per run (the plant): :data:`OVERHEAD_PER_AGENT_S`
  and :data:`OVERHEAD_PER_TICK_S`, from ``benchmarks/runtime.py --cpu`` (docs/performance.md);

against ``cores x Ts x`` :data:`UTILISATION`. When the estimate exceeds it the launcher prints
one warning with the figures and how to spread the agents over machines; with
``--strict-realtime`` it refuses the run instead. Lockstep runs need no admission: they take
as long as they take.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ..agents.compiled import ProblemCache
from ..agents.build import central_agent, link_agent
from ..agents.methods import DISTRIBUTED
from ..plant.system import discretise
from ..protocol.config import RunConfig

__all__ = ["PROBE_TICKS", "OVERHEAD_PER_AGENT_S", "OVERHEAD_PER_TICK_S", "UTILISATION", "Admission", "admit",
           "cores_available", "estimate"]

PROBE_TICKS = 6
#: CPU seconds per agent per tick outside its controller: its transport and messages, and its
#: share of the recorder and of the router (``benchmarks/runtime.py --cpu``, docs/performance.md).
OVERHEAD_PER_AGENT_S = 2.5e-3
#: CPU seconds per tick of the plant and of the recorder's fixed work.
OVERHEAD_PER_TICK_S = 2.0e-3
#: the share of the cores a real-time run may plan to use (the rest absorbs jitter and the OS)
UTILISATION = 0.8


@dataclass(frozen=True)
class Admission:
    """The estimate for one real-time run (seconds of CPU per tick)."""

    n_agents: int
    maths_per_agent_s: float  #: median CPU of one controller step (C-MPC: the central step)
    need_s: float  #: estimated CPU per tick, all processes
    budget_s: float  #: ``cores x Ts x UTILISATION``
    cores: int
    Ts: float

    @property
    def ok(self) -> bool:
        return self.need_s <= self.budget_s

    def message(self) -> str:
        """One line: the figures, and what to do."""
        return (f"real time: this run needs about {self.need_s * 1e3:.0f} ms of CPU per {self.Ts * 1e3:.0f} ms tick "
                f"({self.n_agents} agents x ({self.maths_per_agent_s * 1e3:.2f} ms maths + "
                f"{OVERHEAD_PER_AGENT_S * 1e3:.1f} ms messaging) + {OVERHEAD_PER_TICK_S * 1e3:.1f} ms), more than the "
                f"{self.budget_s * 1e3:.0f} ms that {self.cores} core(s) give at {UTILISATION:.0%}; expect missed inputs. "
                "Spread the agents over machines (rdlmpc router --host <address>, then start agents there with "
                "rdlmpc agent --connect tcp/<address>:<port>; docs/reliability.md), raise run.Ts, or use lockstep")


def cores_available() -> int:
    """Cores this process may run on (its affinity; a container's CPU set)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def estimate(n_agents: int, maths_per_agent_s: float, Ts: float, cores: int, central: bool = False) -> Admission:
    """The arithmetic of the module docstring (pure)."""
    maths = maths_per_agent_s if central else n_agents * maths_per_agent_s
    need = maths + n_agents * OVERHEAD_PER_AGENT_S + OVERHEAD_PER_TICK_S
    return Admission(n_agents=n_agents, maths_per_agent_s=maths_per_agent_s, need_s=need,
                     budget_s=cores * Ts * UTILISATION, cores=cores, Ts=Ts)


def _probe(cfg: RunConfig, cache: ProblemCache | None) -> float:
    """Median CPU seconds of one controller step (module docstring)."""
    system = cfg.system_spec
    dsys = discretise(system, cfg.run.Ts)
    steps: list[float] = []
    if cfg.run.method not in DISTRIBUTED:
        central = central_agent(dsys, cfg.noise, cfg.method_params)
        central.warm_up()
        y = system.output_matrix() @ system.x0_vector()
        for k in range(PROBE_TICKS):
            t0 = time.process_time()
            central.decide(k, y)
            steps.append(time.process_time() - t0)
        return float(np.median(steps))
    N = system.n_agents
    for i in sorted({0, N // 2, N - 1}):
        agent = link_agent(cfg.run.method, dsys, i, cfg.noise, cfg.method_params, cache)
        agent.warm_up()
        a = system.agents[i]
        y = a.C @ a.x0
        for k in range(PROBE_TICKS):
            t0 = time.process_time()
            agent.measure(k, y)
            agent.decide({})  # no neighbour heard: each is bridged by the agent's own prediction
            steps.append(time.process_time() - t0)
    return float(np.median(steps))


def admit(cfg: RunConfig, cache: ProblemCache | None = None, cores: int | None = None) -> Admission:
    """Measure (:func:`_probe`) and estimate a real-time run of ``cfg``."""
    return estimate(cfg.n_agents, _probe(cfg, cache), cfg.run.Ts, cores or cores_available(),
                    central=cfg.run.method not in DISTRIBUTED)
