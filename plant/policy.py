"""Which input the plant applies to a link at a tick: fresh, late, planned, held or zero.

Pure (no I/O); the plant node calls :func:`next_input` once per link and tick.

Packetized predictive control: every ``Control`` carries the agent's planned inputs for the
next ticks (``plan``, shape ``(H, m)``: ``u(k+1..k+H | k)``). When a link's input for tick
``k`` misses its deadline, the plant

1. applies the link's input for ``k - 1`` if that arrived late, during this tick (the link is
   alive, one sample behind): the input that message *planned* for ``k`` (``plan[0]``) when it
   has a plan, else its own input one sample late (``late``);
2. else applies the next element of the last plan it received, for up to the plan's length
   (``planned``);
3. only then holds the last applied input (``held``), for ``zero_after`` ticks;
4. and then applies zero (``zeroed``): the fallback for a dead link.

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
    """What a link's controller sent for one tick: its input and its plan ``(H, m)``."""

    u: np.ndarray
    plan: np.ndarray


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

    ``fresh``: the link's message for ``k``, if it arrived in time; ``late``: its message for
    ``k - 1``, if that arrived during tick ``k``; ``zero_after``: ticks to hold the last input
    once the plan has run out, before zeroing it.
    """
    if fresh is not None:
        return fresh.u, FRESH, LinkInputs(last=fresh.u, plan=fresh.plan, made_at=k, received_at=k)
    if late is not None:
        u = late.plan[0] if len(late.plan) else late.u
        return u, LATE, LinkInputs(last=u, plan=late.plan, made_at=k - 1, received_at=k)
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
