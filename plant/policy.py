"""Which input the plant applies to a link at a tick: fresh, scheduled, late, planned, held or zero.

Pure (no I/O); the plant node calls :func:`next_input` once per link and tick.

Packetized predictive control: every ``Control`` carries the agent's planned inputs for the
next ticks (``plan``, shape ``(H, m)``: ``u(k+1..k+H | k)``). When a link's input for tick
``k`` misses its deadline, the plant

1. applies the newest input for an earlier tick ``j < k`` that arrived during this tick, if it is
   newer than any it applied before (the link is alive, ``k - j`` samples behind): the input that
   message *planned* for ``k`` (``plan[k - j - 1]``) while its plan reaches ``k``; without a plan,
   only a message one sample late is applied, as its own input (``late``);
2. else applies the next element of the last plan it received, for up to the plan's length
   (``planned``);
3. only then holds the last applied input (``held``), for ``zero_after`` ticks;
4. and then applies zero (``zeroed``): the fallback for a dead link.

A link that falls several samples behind (an agent starved of CPU) thus still steers its link
with what it planned for the tick at hand, however late its messages are, while the plan reaches.
Without plans (``H = 0``) this is exactly the plant of before: late, held, zeroed. A plan is
what the controller itself would have applied from its own prediction, so the loop keeps its
feedback structure through a few missed samples; holding an input on an open-loop unstable
link, or zeroing it, lets it run away.

Scheduled decisions (``run.decide_every = d``, multi-rate packetized predictive control): link
``i`` decides only on ticks ``k`` with ``k % d == i % d`` (:func:`decides_at`). On its other ticks
the plant applies, by design, the row for ``k`` of the plan sent at its last decision tick
(:func:`last_decision`), counted ``scheduled``, not as a miss: it arrived in time, or during this
tick; before a link's first decision, its starting input (zero). A decision tick without a fresh
input is a miss as before, and so is an off-tick whose decision never came (the fallbacks above).
With ``d = 1`` every tick is a decision tick and nothing changes.

The first tick (:func:`waits_for_every_input`): in real time too, the plant waits at tick 0 for every input due,
as lockstep does at every tick (up to ``run.input_deadline``; at tick 0, in either mode, :data:`FIRST_TICK_WAIT`
times it), and the wall clock of the period starts when they are in. Tick 0 is the one decision each controller
makes without a last certified solution (rd-lmpc chooses ``kappa`` on the whole ``alpha_search`` grid there:
several solves of eq. 20 instead of one, in every agent at once), so a plant that started its period with
``y(0)`` had every link late at ticks 0 and 1 wherever the agents' first decisions together outgrew one period.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "FRESH",
    "SCHEDULED",
    "LATE",
    "PLANNED",
    "HELD",
    "ZEROED",
    "SOURCES",
    "LinkInputs",
    "Sent",
    "ON_TIME",
    "BEFORE_MEASUREMENT",
    "STALE",
    "admit_control",
    "decides_at",
    "last_decision",
    "next_input",
    "waits_for_every_input",
    "input_wait",
    "FIRST_TICK_WAIT",
    "period_start",
    "CLOCK_SLIP",
]

FRESH, SCHEDULED, LATE, PLANNED, HELD, ZEROED = "fresh", "scheduled", "late", "planned", "held", "zeroed"
SOURCES = (FRESH, SCHEDULED, LATE, PLANNED, HELD, ZEROED)
#: the sources that are not deadline misses
ON_TIME = (FRESH, SCHEDULED)


#: why the plant refuses a Control (its counter ``rejected.<reason>``): for a tick whose measurement it has not
#: published yet (no genuine controller can have computed it), or too old to be applied
BEFORE_MEASUREMENT, STALE = "before_measurement", "stale_tick"


def admit_control(k: int, current: int, measured: int, window: int) -> str | None:
    """Whether the plant takes a Control for tick ``k`` now: None, or why not.

    ``current``: the tick in progress; ``measured``: the last tick whose ``y(k)`` the plant has published
    (-1 before the first); ``window``: how many ticks late an input may still be applied
    (``late_window``). A Control for a tick after ``measured`` arrived before its measurement existed: a
    controller cannot have made it from ``y(k)``, so it is refused (not queued for later), whoever sent it.
    """
    if k > measured:
        return BEFORE_MEASUREMENT
    if k < current - window:
        return STALE
    return None


#: Share of a period by which a real-time tick may begin after its scheduled start before the plant's clock slips
#: to when it really began (:func:`period_start`).
CLOCK_SLIP = 0.5


def period_start(scheduled: float, began: float, Ts: float) -> float:
    """When a real-time tick's period starts (monotonic [s]): at its schedule, ``scheduled``; or, when the plant
    itself began the tick more than :data:`CLOCK_SLIP` of a period late (stopped, starved of CPU), at ``began``.

    The plant is the run's clock. Kept on its schedule after falling behind by many periods, it would run the
    ticks it owes back to back, each with its deadline already past, so every link would miss every one of them
    until its plan ran out and its input was zeroed: an 8 s stop of the plant so turned the ``fast`` chain at
    N = 64 into a divergence. Slipped, the period the controllers get after ``y(k)`` is a whole one again, and
    the simulated time lags the wall clock by the stop."""
    return began if began > scheduled + CLOCK_SLIP * Ts else scheduled


def decides_at(k: int, link: int, every: int) -> bool:
    """Whether link ``link`` decides at tick ``k`` with ``run.decide_every = every``: staggered by link,
    so each tick has about ``N / every`` decisions."""
    return k % every == link % every


#: How many times ``run.input_deadline`` the plant waits at tick 0 for every input due (:func:`input_wait`).
#: The first decision is each controller's most expensive (module notes: rd-lmpc picks ``kappa`` on the
#: whole ``alpha_search`` grid, in every agent at once), so on a loaded machine the inputs of tick 0 were
#: the ones to miss a deadline that every later tick kept; and a lockstep run with a miss is no longer the
#: reference loop's.
FIRST_TICK_WAIT = 5.0


def input_wait(k: int, input_deadline: float) -> float:
    """How long after ``y(k)`` goes out the plant waits for tick ``k``'s inputs when it waits for every one
    (:func:`waits_for_every_input`) [s]: ``input_deadline``, and :data:`FIRST_TICK_WAIT` times it at tick 0."""
    return input_deadline * FIRST_TICK_WAIT if k == 0 else input_deadline


def waits_for_every_input(k: int, realtime: bool) -> bool:
    """Whether the plant waits at tick ``k`` for every input due (up to ``run.input_deadline``) before it applies
    them: at every tick in lockstep; in real time at tick 0 only, whose period lasts until they are in (module
    notes), so an agent's input for tick 0 is late only once the plant has moved on."""
    return not realtime or k == 0


def last_decision(k: int, link: int, every: int) -> int:
    """The last tick ``<= k`` at which ``link`` decides (negative: none yet)."""
    return k - (k - link) % every


class Sent(NamedTuple):
    """What a link's controller sent for tick ``k``: its input and its plan ``(H, m)`` for ``k + 1 ..``.

    Named tuples, this and :class:`LinkInputs`: the plant makes one of each per link and tick, a third of the
    cost of a frozen dataclass (and as immutable)."""

    u: np.ndarray
    plan: np.ndarray
    k: int


class LinkInputs(NamedTuple):
    """What the plant remembers of one link between ticks."""

    last: np.ndarray  #: the input applied at the previous tick
    plan: np.ndarray  #: the last plan received, ``(H, m)``: inputs for ticks ``made_at + 1 ..``
    made_at: int = -1  #: the tick of the message that carried it (-1: nothing received yet)
    received_at: int = -1  #: the tick during which it arrived (``made_at + 1`` if it was late)

    @classmethod
    def start(cls, m: int) -> "LinkInputs":
        """A link before its first input: zero, no plan."""
        return cls(last=np.zeros(m), plan=np.zeros((0, m)))


def next_input(
    state: LinkInputs, k: int, fresh: Sent | None, late: Sent | None, zero_after: int, due: int | None = None
) -> tuple[np.ndarray, str, LinkInputs]:
    """The input to apply at tick ``k``, where it came from (:data:`SOURCES`), and the new state.

    ``fresh``: the link's message for ``k``, if it arrived in time; ``late``: its newest message
    for an earlier tick that arrived during tick ``k`` (ignored unless newer than the last one
    applied); ``zero_after``: ticks to hold the last input once the plan has run out, before
    zeroing it; ``due``: with scheduled decisions, the link's last decision tick
    (:func:`last_decision`), ``k`` itself or None on a decision tick.
    """
    if fresh is not None:
        return fresh.u, FRESH, LinkInputs(last=fresh.u, plan=fresh.plan, made_at=k, received_at=k)
    if due is not None and due < k:
        scheduled = _scheduled(state, k, late, due)
        if scheduled is not None:
            return scheduled
    if late is not None and state.made_at < late.k < k:
        row = k - late.k - 1  # this tick's row of the late message's plan
        if row < len(late.plan):
            u = late.plan[row]
            return u, LATE, LinkInputs(last=u, plan=late.plan, made_at=late.k, received_at=k)
        if row == 0:  # no plan: the link's own input, one sample late
            return late.u, LATE, LinkInputs(last=late.u, plan=late.plan, made_at=late.k, received_at=k)
        state = state._replace(plan=late.plan, made_at=late.k, received_at=k)  # alive, but its plan is spent
    if state.made_at >= 0:
        i = k - state.made_at - 1  # this tick's row of the last plan
        if 0 <= i < len(state.plan):
            u = state.plan[i]
            return u, PLANNED, state._replace(last=u)
        # ticks since the last input applied from a message ran out: its own tick, or its plan's last
        held_for = k - max(state.received_at, state.made_at + len(state.plan))
    else:
        held_for = k + 1  # nothing ever received
    if held_for <= zero_after:
        return state.last, HELD, state
    zero = np.zeros_like(state.last)
    return zero, ZEROED, state._replace(last=zero)


def _scheduled(state: LinkInputs, k: int, late: Sent | None, due: int) -> tuple[np.ndarray, str, LinkInputs] | None:
    """An off-tick's input by the schedule: the row for ``k`` of the plan made at ``due``, whether it came in
    time or during this tick (``late``); before any decision (``due < 0``) the starting input. None: the
    decision at ``due`` is missing or its plan does not reach ``k``, and the miss policy decides."""
    if due < 0:
        return (state.last, SCHEDULED, state) if state.made_at < 0 else None
    row = k - due - 1
    if late is not None and late.k == due and state.made_at < due and row < len(late.plan):
        u = late.plan[row]
        return u, SCHEDULED, LinkInputs(last=u, plan=late.plan, made_at=due, received_at=k)
    if state.made_at == due and row < len(state.plan):
        u = state.plan[row]
        return u, SCHEDULED, state._replace(last=u)
    return None
