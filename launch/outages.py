"""The outages of a run as the launcher saw them: each peer's down and up, with times and the ticks affected.

The launcher's :class:`~rdlmpc.protocol.peers.PeerMonitor` reports a node down when its liveliness token
goes (``liveliness_lost``: the process died, or Zenoh's lease on its link expired) or when its heartbeat is older
than :data:`~rdlmpc.protocol.peers.HEARTBEAT_TIMEOUT` (``heartbeat_stale``: a stall, a frozen process, or a
network cut shorter than the lease), and up when both are back. Each change is a :class:`PeerMark` (printed as it
happens, :func:`mark_line`); at the end they pair into :class:`Outage` s, each with the ticks the plant ran
meanwhile and what covered that node's link there (its last plan, a held or a zeroed input), from the plant's
:class:`~rdlmpc.protocol.messages.PlantStats` (:func:`outages`, :func:`outage_lines`). Pure: no I/O.

Times are the launcher's: the wall clock of its machine and seconds since the launch. A change is seen when the
monitor decides it, so a stall starts up to ``HEARTBEAT_TIMEOUT`` after the node's last heartbeat.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from ..protocol.keys import agent_node
from ..protocol.security import LAUNCHER

#: The launcher's run events that mark a peer's change (:func:`recorded_marks`): down, for either reason, and up.
PEER_EVENTS = ("liveliness_lost", "heartbeat_stale", "up")


@dataclass(frozen=True)
class PeerMark:
    """One change of a peer as the launcher heard it."""

    t: float  #: seconds since the launch
    wall: float  #: the launcher's wall clock, seconds since the epoch
    node: str
    event: str  #: "liveliness_lost" | "heartbeat_stale" | "up"
    tick: int  #: the next tick the plant had not reported yet (ticks reported so far)


@dataclass(frozen=True)
class Outage:
    """A node down from ``start`` to ``end`` (``None``: not back by the end of the run)."""

    node: str
    link: int | None  #: the node's link (an agent), else None
    start: PeerMark
    end: PeerMark | None
    ticks: tuple[int, int]  #: ticks the plant ran while it was down: [first, last + 1)
    misses: int  #: deadline misses run-wide over those ticks
    planned: int  #: of those ticks, how many the node's link ran on its last plan
    held: int  #: ... on its held input
    zeroed: int  #: ... on zero input

    @property
    def why(self) -> str:
        return self.start.event


def clock(wall: float) -> str:
    """``HH:MM:SS.s`` on the launcher's local clock."""
    return time.strftime("%H:%M:%S", time.localtime(wall)) + f".{int(wall * 10) % 10}"


def mark_line(mark: PeerMark) -> str:
    """The launcher's line for one change, e.g. ``agent-2: heartbeat_stale at 19:42:03.4 (12.3 s after launch,
    tick 81)``."""
    return f"{mark.node}: {mark.event} at {clock(mark.wall)} ({mark.t:.1f} s after launch, tick {mark.tick})"


def _link(node: str, n_links: int) -> int | None:
    return next((i for i in range(n_links) if agent_node(i) == node), None)


def outages(marks: list[PeerMark], stats: list[Any], n_links: int) -> list[Outage]:
    """Pair each node's down with its next up, in the order they began; a second down before an up (a stall
    that became a lost token) belongs to the same outage. ``stats``: the plant's ``PlantStats`` (``k``,
    ``deadline_misses_total``, ``planned``, ``held``, ``zeroed``)."""
    by_k = {s.k: s for s in stats}
    end_tick = max(by_k) + 1 if by_k else 0
    open_: dict[str, PeerMark] = {}
    spans: list[tuple[PeerMark, PeerMark | None]] = []
    for m in marks:
        if m.event != "up":
            open_.setdefault(m.node, m)
        elif m.node in open_:
            spans.append((open_.pop(m.node), m))
    spans.extend((m, None) for m in open_.values())
    spans.sort(key=lambda s: s[0].t)
    found = []
    for start, end in spans:
        first, stop = start.tick, (end.tick if end is not None else end_tick)
        ticks = [by_k[k] for k in range(first, stop) if k in by_k]
        before = by_k.get(first - 1)
        misses = (ticks[-1].deadline_misses_total - (before.deadline_misses_total if before else 0)) if ticks else 0
        link = _link(start.node, n_links)
        count = (lambda attr: sum(link in getattr(s, attr) for s in ticks)) if link is not None else (lambda attr: 0)
        found.append(
            Outage(
                start.node, link, start, end, (first, stop), misses, count("planned"), count("held"), count("zeroed")
            )
        )
    return found


def recorded_marks(events: list[tuple[int, Any]], t0_ns: int) -> list[PeerMark]:
    """The launcher's peer changes as the recording holds them: each is a ``RunEvent`` of the launcher
    (:data:`PEER_EVENTS`, the peer's node as its detail, the ticks reported so far as its ``k``), received by
    the recorder at ``t`` ns of its clock (``events``: ``(t, RunEvent)`` in the file's order). ``t0_ns``: the
    recording's first message, from which the marks' seconds are counted."""
    return [
        PeerMark((t - t0_ns) / 1e9, t / 1e9, ev.detail, ev.event, ev.k)
        for t, ev in events
        if ev.node == LAUNCHER and ev.event in PEER_EVENTS and ev.detail
    ]


def outage_lines(found: list[Outage], Ts: float, since: str = "launch") -> list[str]:
    """One line per outage, for the end of the launcher's output or of a replay (none: no line). ``since``:
    what the marks' seconds count from (the launch; a replay's: the recording's start)."""
    lines = []
    for o in found:
        until = f"to {clock(o.end.wall)} ({o.end.t:.1f} s)" if o.end is not None else "to the end of the run"
        first, stop = o.ticks
        ticks = f"ticks {first}..{stop - 1} (t = {first * Ts:.1f}..{stop * Ts:.1f} s)" if stop > first else "no tick"
        covered = (
            f"; link {o.link}: {o.planned} ticks on its last plan, {o.held} held, {o.zeroed} zeroed"
            if o.link is not None
            else ""
        )
        lines.append(
            f"outage: {o.node} {o.why} from {clock(o.start.wall)} ({o.start.t:.1f} s after {since}) {until}: "
            f"{ticks}, {o.misses} deadline misses run-wide{covered}"
        )
    return lines


__all__ = ["Outage", "PEER_EVENTS", "PeerMark", "clock", "mark_line", "outage_lines", "outages", "recorded_marks"]
