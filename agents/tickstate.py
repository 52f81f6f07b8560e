"""What an agent node keeps between the messages of a tick, and its timing rules: pure, without Zenoh.

:class:`TickState` gathers the messages of the ticks an agent has not finished; its methods say whether a
message is usable now (:meth:`TickState.window`), how long to wait for the neighbours' estimates
(:meth:`TickState.estimate_wait`), by when the controller's optional solves must end
(:meth:`TickState.decide_by`) and whether an input is too late for its tick (:meth:`TickState.too_late`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..plant.policy import waits_for_every_input
from ..protocol.config import RunConfig
from ..protocol.messages import Measurement
from .agent import Outgoing, PlanIterate
from .outbox import CertificateIssuer
from .pnpnode import AgentTopology

#: Ticks ahead of the one in progress that a message may be for; anything further is rejected.
#: Generous, because in real time a slow agent may be several samples behind and must catch up
#: tick by tick (its filter needs every sample), while a tick id far ahead is surely corrupt.
FAR_FUTURE = 100
#: Ticks an agent may lag behind the newest measurement it holds before it gives up on the
#: missed ones and resynchronises (filter restarted from the newest measurement).
RESYNC_LAG = 5
#: Share of a period an agent assumes the measurement took to reach it and its input takes to reach the
#: plant, when it judges whether its input is still in time (TickState.too_late).
LATE_MARGIN = 0.1
#: Share of a period kept, after the controller's optional solves of eq. 20 (its alpha grid, the K = 0 re-solve),
#: for the rest of the step (the QP, the check of (*), the messages): those solves stop at
#: ``1 - LATE_MARGIN - SOLVE_RESERVE`` of a period after ``y(k)`` arrived (:meth:`TickState.solve_budget`).
SOLVE_RESERVE = 0.2


@dataclass
class TickState:
    """Messages gathered for the ticks an agent has not finished yet."""

    next_k: int | None = 0  #: None: not synchronised yet (a rejoining agent)
    measurements: dict[int, Measurement] = field(default_factory=dict)
    estimates: dict[int, dict[int, Outgoing]] = field(default_factory=dict)
    measured_at: float | None = None  # monotonic time the current tick's measurement was processed
    t0: float = 0.0  # perf_counter at that moment, for the step time

    n_ticks: int | None = None  #: ticks of the run: no message can be for a later one
    #: cooperative iterations (``rd_lmpc.iterations``): the neighbours' plans by (tick, iterate), the
    #: iterate whose plans the agent waits for (None: not iterating) and when it published its own
    plans: dict[tuple[int, int], dict[int, PlanIterate]] = field(default_factory=dict)
    waiting_q: int | None = None
    iterate_at: float = 0.0
    missing: list[int] = field(default_factory=list)  # neighbours whose estimate of this tick missed
    iteration_note: str = ""  # what the certificate's detail says about a missed iterate
    #: real time: the sample period, and when each tick's measurement arrived (monotonic), to tell
    #: whether an input is still in time for its tick (:meth:`too_late`); None in lockstep
    period: float | None = None
    arrived: dict[int, float] = field(default_factory=dict)
    #: how long to wait for the neighbours' estimates [s] at a tick the plant waits for every input (in real time,
    #: tick 0: ``run.neighbour_deadline`` as in lockstep, since no input is late there); None: the node's deadline
    full_wait: float | None = None
    #: ``run.decide_every``: the controller runs on this agent's ticks of the schedule only (:func:`decides_at`)
    decide_every: int = 1
    #: the certificate in force, published when it changes
    issuer: CertificateIssuer = field(default_factory=lambda: CertificateIssuer())
    #: plug and play (:class:`~rdlmpc.agents.pnpnode.AgentTopology`): the topology this agent follows; None: fixed
    topology: AgentTopology | None = None

    def too_late(self, k: int) -> bool:
        """Whether an input for tick ``k`` finished now misses the plant's deadline (real time): the next
        measurement is in, or a period (less :data:`LATE_MARGIN` of it for the way here) has passed since
        ``y(k)`` arrived."""
        if self.period is None:
            return False
        if waits_for_every_input(k, realtime=True):  # the plant waits for tick 0's inputs: late once it moved on
            return k + 1 in self.measurements
        t = self.arrived.get(k)
        return k + 1 in self.measurements or (
            t is not None and time.monotonic() > t + (1.0 - LATE_MARGIN) * self.period
        )

    def estimate_wait(self, k: int, deadline: float) -> float:
        """How long after ``y(k)`` to wait for the neighbours' estimates of tick ``k`` [s]: ``deadline`` (the node's,
        :func:`effective_neighbour_deadline`), or :attr:`full_wait` in real time at a tick the plant waits for
        every input. At tick 0 every agent of a run solves and publishes at once: half a period is too short for a
        neighbour in another process then, and a neighbour never heard from is predicted with a wide error
        (:meth:`~rdlmpc.agents.agent.LinkAgent.substitute`)."""
        if self.period is not None and self.full_wait is not None and waits_for_every_input(k, realtime=True):
            return max(deadline, self.full_wait)
        return deadline

    def solve_budget(self, k: int, now: float) -> float | None:
        """Seconds of solver time the controller may spend on eq. 20 beyond its first solve at tick ``k``, at
        monotonic time ``now`` (:attr:`~rdlmpc.agents.base.LocalObservation.solve_budget`): until
        ``1 - LATE_MARGIN - SOLVE_RESERVE`` of a period after ``y(k)`` arrived; None (no limit) in lockstep and at a
        tick the plant waits for every input."""
        if self.period is None or waits_for_every_input(k, realtime=True):
            return None
        t = self.arrived.get(k)
        if t is None:
            return None
        return max(0.0, t + (1.0 - LATE_MARGIN - SOLVE_RESERVE) * self.period - now)

    def wake_at(self, deadline: float, iteration_deadline: float) -> float | None:
        """Monotonic time the current wait ends (estimates, or an iterate's plans); None: no wait running."""
        if self.waiting_q is not None:
            return self.iterate_at + iteration_deadline
        if self.measured_at is None or self.next_k is None:
            return None
        return self.measured_at + self.estimate_wait(self.next_k, deadline)

    def window(self, k: int, kind: str = "estimate") -> str | None:
        """Why a message for tick ``k`` is unusable now, or None.

        Any message for a tick at or beyond the end of the run is ``future_tick``. An estimate
        more than :data:`FAR_FUTURE` ticks ahead is too; a measurement is not, so an agent that
        fell far behind (resumed after SIGSTOP) still sees where the plant is and resynchronises.
        """
        if self.n_ticks is not None and k >= self.n_ticks:
            return "future_tick"
        if self.next_k is None:
            return None  # not synchronised: anything may be the current tick (pruned on sync)
        if k < self.next_k:
            return "stale_tick"
        if kind != "measurement" and k > self.next_k + FAR_FUTURE:
            return "future_tick"
        return None


def effective_neighbour_deadline(cfg: RunConfig) -> float:
    """``neighbour_deadline``; in real time at most half a sample, so the input still makes its tick.

    With cooperative iterations (``rd_lmpc.iterations = p``) the wait for the estimates and each
    of the ``p - 1`` waits for the neighbours' plans share that half sample in real time: each
    gets ``1 / p`` of it (:func:`iteration_deadline`). In lockstep each wait gets the whole deadline.
    """
    d = cfg.run.neighbour_deadline
    if cfg.run.mode != "realtime":
        return d
    return min(d, 0.5 * cfg.run.Ts) / (cfg.plans_per_tick + 1)


def iteration_deadline(cfg: RunConfig) -> float:
    """How long an agent waits for its neighbours' plans of one iterate before it keeps its last one [s]."""
    return effective_neighbour_deadline(cfg)


def resync_lag(st: TickState) -> int:
    """Ticks behind the newest measurement an agent may be before it resynchronises: :data:`RESYNC_LAG`; in
    lockstep with scheduled decisions ``decide_every - 1`` more, how far the plant may lawfully run ahead of an
    agent between its decisions (it waits only for the links due), so a lockstep run stays deterministic."""
    return RESYNC_LAG + (st.decide_every - 1 if st.period is None else 0)
