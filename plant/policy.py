"""Which input the plant applies to a link at a tick: fresh, late, planned, held or zero.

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
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["FRESH", "LATE", "PLANNED", "HELD", "ZEROED", "SOURCES", "LinkInputs", "Sent", "next_input"]

FRESH, LATE, PLANNED, HELD, ZEROED = "fresh", "late", "planned", "held", "zeroed"
SOURCES = (FRESH, LATE, PLANNED, HELD, ZEROED)


@dataclass(frozen=True)
class Sent:
    """What a link's controller sent for tick ``k``: its input and its plan ``(H, m)`` for ``k + 1 ..``."""

    u: np.ndarray
    plan: np.ndarray
    k: int


@dataclass(frozen=True)
class LinkInputs:
    """What the plant remembers of one link between ticks."""

    last: np.ndarray  #: the input applied at the previous tick
    plan: np.ndarray  #: the last plan received, ``(H, m)``: inputs for ticks ``made_at + 1 ..``
    made_at: int = -1  #: the tick of the message that carried it (-1: nothing received yet)
    received_at: int = -1  #: the tick during which it arrived (``made_at + 1`` if it was late)

    @classmethod
    def start(cls, m: int) -> "LinkInputs":
        """A link before its first input: zero, no plan."""
        return cls(last=np.zeros(m), plan=np.zeros((0, m)))


def next_input(state: LinkInputs, k: int, fresh: Sent | None, late: Sent | None,
               zero_after: int) -> tuple[np.ndarray, str, LinkInputs]:
    """The input to apply at tick ``k``, where it came from (:data:`SOURCES`), and the new state.

    ``fresh``: the link's message for ``k``, if it arrived in time; ``late``: its newest message
    for an earlier tick that arrived during tick ``k`` (ignored unless newer than the last one
    applied); ``zero_after``: ticks to hold the last input once the plan has run out, before
    zeroing it.
    """
    if fresh is not None:
        return fresh.u, FRESH, LinkInputs(last=fresh.u, plan=fresh.plan, made_at=k, received_at=k)
    if late is not None and state.made_at < late.k < k:
        row = k - late.k - 1  # this tick's row of the late message's plan
        if row < len(late.plan):
            u = late.plan[row]
            return u, LATE, LinkInputs(last=u, plan=late.plan, made_at=late.k, received_at=k)
        if row == 0:  # no plan: the link's own input, one sample late
            return late.u, LATE, LinkInputs(last=late.u, plan=late.plan, made_at=late.k, received_at=k)
        state = replace(state, plan=late.plan, made_at=late.k, received_at=k)  # alive, but its plan is spent
    if state.made_at >= 0:
        i = k - state.made_at - 1  # this tick's row of the last plan
        if 0 <= i < len(state.plan):
            u = state.plan[i]
            return u, PLANNED, replace(state, last=u)
        # ticks since the last input applied from a message ran out: its own tick, or its plan's last
        held_for = k - max(state.received_at, state.made_at + len(state.plan))
    else:
        held_for = k + 1  # nothing ever received
    if held_for <= zero_after:
        return state.last, HELD, state
    zero = np.zeros_like(state.last)
    return zero, ZEROED, replace(state, last=zero)
