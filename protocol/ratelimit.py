"""Per-key rate limits: a flood on one sender's keys cannot starve a node's loop.

The router's access-control list (``launch.security``) already makes the key name its sender:
only agent *i* may publish on ``link/<i>/estimate``, only the plant on measurements. What the
ACL cannot bound is *how much* a sender publishes. A holder of one agent's credentials (or
anybody, under ``--insecure``) could put tens of thousands of well-formed stale estimates a
second: each receiver would decode every one of them before it could reject them as stale,
and the recorder would write them all.

A :class:`RateLimits` gives every key a token bucket (:func:`budget_of`) sized from what an
honest sender publishes on it per tick (one message), times the fastest tick rate the run can have
(``RATE_HEADROOM / Ts`` in real time, :data:`LOCKSTEP_TICK_RATE` in lockstep), plus a
time-based allowance for heartbeats and events. A sample over its key's budget is not decoded; it goes through
a triage that costs a fraction of a decode (:meth:`RateLimits.triage`): its tick is read with a bare
msgpack unpack, and the sample goes on only if it is the first one on its key for that tick
(on a ``plan`` key: for that tick and cooperative iterate, so each of the ``rd_lmpc.iterations - 1``
plans of a tick has its own place) and the receiver wants that tick. Everything else is refused, counted
(``rate_limited.<sender>``) and never recorded. So a flood of stale or repeated messages is
dropped cheaply, while the real message of the tick still gets through even if the flood
shares its key (a holder of agent *i*'s credentials flooding agent *i*'s own estimates): the
run is unchanged, bit for bit in lockstep, and the recorder keeps every real message. Honest
traffic stays far inside its budget, so the triage only ever runs under a flood.

Pure: no I/O, the clock is passed in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import msgpack

from .keys import LOG_TOPIC, ROOT, VERSION_CHUNK

__all__ = [
    "RATE_HEADROOM",
    "LOCKSTEP_TICK_RATE",
    "BURST_TICKS",
    "EVENT_RATE",
    "EVENT_BURST",
    "LOG_RATE",
    "LOG_BURST",
    "TokenBucket",
    "TICK_TOPICS",
    "sender_of",
    "budget_of",
    "peek_tick",
    "peek_ints",
    "RateLimits",
]

#: a real-time run's budget is this many times its tick rate (a late tick and the next one
#: can arrive together; an agent catching up skips to the newest measurement instead of
#: replaying its backlog, so it never needs more).
RATE_HEADROOM = 4.0
#: ticks per second assumed in lockstep, where the plant steps as soon as every input is in.
#: Every agent solves at least one LMI or QP per tick (about a millisecond on one core even
#: for one small agent), so no honest lockstep run comes near it.
LOCKSTEP_TICK_RATE = 1000.0
#: ticks' worth of messages a bucket holds when full (a burst, e.g. a late tick and the next).
BURST_TICKS = 20.0
#: messages per second every bucket allows on top of its per-tick traffic: heartbeats (2 per
#: second), run events (a handful per run, a burst at start and at stop).
EVENT_RATE = 20.0
EVENT_BURST = 50.0
#: log records a node forwards at most (its own cap, :class:`~rdlmpc.protocol.nodelog.NodeLogHandler`):
#: records per second and burst, half of what its receivers allow its log key (the time-based
#: allowance above), so an honest node's logs are never refused on the way.
LOG_RATE = EVENT_RATE / 2
LOG_BURST = EVENT_BURST / 2

#: a link's topics and who publishes them (the plant measures; agent i, or the central
#: controller, sends the rest).
_PLANT_LINK_TOPICS = ("measurement",)


def sender_of(key: str, central: bool = False) -> str | None:
    """The node that may publish on ``key`` (``plant``, ``agent-3``, ``central``, ...), or ``None``.

    Mirrors the access-control list: ``link/<i>/measurement`` is the plant's,
    ``link/<i>/control`` the central controller's when there is one, the other link topics
    agent *i*'s; ``plant/**``, ``central/**`` and ``node/<name>/**`` name their sender.
    ``None`` for a key outside the layout (a receiver refuses it).
    """
    parts = _rest(key)
    if not parts:
        return None
    if parts[0] == "link" and len(parts) == 3:
        if parts[2] in _PLANT_LINK_TOPICS:
            return "plant"
        if central and parts[2] == "control":
            return "central"
        return f"agent-{parts[1]}"
    if parts[0] in ("plant", "central") and len(parts) >= 2:
        return parts[0]
    if parts[0] == "node" and len(parts) >= 3 and parts[1]:
        return parts[1]
    return None


#: topics an honest sender publishes once per tick; the others (heartbeats) are time-based.
TICK_TOPICS = frozenset({"measurement", "estimate", "control", "certificate", "truth", "stats"})


#: the topic of the cooperative iterations' plans: ``rd_lmpc.iterations - 1`` messages per tick.
PLAN_TOPIC = "plan"


def budget_of(key: str, central: bool = False, plans_per_tick: int = 0) -> tuple[str, str, float] | None:
    """``(bucket, sender, per_tick)`` for ``key``, or ``None`` if it names no sender.

    Each tick topic has its own bucket (a flood on one agent's estimates does not cost that
    agent's controls their place in the recording) with one message per tick, the plans of the
    cooperative iterations ``plans_per_tick`` (``rd_lmpc.iterations - 1``); a node's
    ``node/<name>/**`` keys share one bucket per node (there are as many such keys as a
    sender cares to invent), with only the time-based allowance, except its log key
    ``node/<name>/log``, which has a bucket of its own: a burst of warnings cannot starve the
    node's life-cycle events.
    """
    sender = sender_of(key, central)
    if sender is None:
        return None
    parts = _rest(key)
    if parts[0] == "node":
        if len(parts) == 3 and parts[2] == LOG_TOPIC:
            return f"node/{sender}/{LOG_TOPIC}", sender, 0.0
        return f"node/{sender}", sender, 0.0
    if parts[-1] == PLAN_TOPIC:
        return "/".join(parts), sender, float(plans_per_tick)
    return "/".join(parts), sender, 1.0 if parts[-1] in TICK_TOPICS else 0.0


def _rest(key: str) -> list[str]:
    """The chunks of ``key`` after ``rdlmpc/<run>/v1``, or ``[]`` for a key outside the layout."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[2] != VERSION_CHUNK:
        return []
    return parts[3:]


def peek_tick(data: bytes) -> int | None:
    """The ``k`` field of an encoded message, without validating anything else; ``None`` if absent.

    A bare unpack: about a tenth of a full decode. Never raises.
    """
    return peek_ints(data, "k")[0]


def peek_ints(data: bytes, *names: str) -> tuple[int | None, ...]:
    """The integer fields ``names`` of an encoded message (one bare unpack, nothing else validated);
    ``None`` for one that is absent or not an int, all ``None`` for a malformed payload. Never raises."""
    try:
        obj = msgpack.unpackb(data, raw=False)
    except Exception:  # any malformed payload: no fields
        return (None,) * len(names)
    if not isinstance(obj, dict):
        return (None,) * len(names)
    return tuple(v if type(v := obj.get(n)) is int else None for n in names)


@dataclass
class TokenBucket:
    """``rate`` tokens a second up to ``burst``; :meth:`take` spends one if there is one."""

    tokens: float
    last: float
    rate: float
    burst: float

    @classmethod
    def full(cls, rate: float, burst: float, now: float) -> "TokenBucket":
        return cls(burst, now, rate, burst)

    def take(self, now: float) -> bool:
        """Refill for the time since the last call, then spend one token: False if none is left."""
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class RateLimits:
    """A token bucket per key, one per node for its `node/<name>/**` keys (module docstring).

    ``over_budget(key, now)`` is the whole interface: ``None`` to go on and decode the sample,
    else who is refused (the sender over its budget, or ``unknown`` for a key that names no
    sender), also counted in :attr:`refused`.
    """

    n_links: int
    tick_rate: float  #: ticks per second the budget assumes
    n_ticks: int  #: ticks of the run (a tick outside ``[0, n_ticks]`` is never wanted)
    central: bool = False
    plans_per_tick: int = 0  #: cooperative iterations' plans per tick and agent (``rd_lmpc.iterations - 1``)
    refused: dict[str, int] = field(default_factory=dict)  #: sender (or ``unknown``) -> samples refused
    _buckets: dict[str, TokenBucket] = field(default_factory=dict, repr=False)
    _keys: dict[str, tuple[str, str, float] | None] = field(default_factory=dict, repr=False)
    _seen: dict[str, bytearray] = field(default_factory=dict, repr=False)  #: key -> ticks let through by triage

    @classmethod
    def for_run(
        cls, n_links: int, n_ticks: int, Ts: float, realtime: bool, central: bool = False, plans_per_tick: int = 0
    ) -> "RateLimits":
        """The limits of a run of ``n_ticks`` ticks of ``Ts`` seconds over ``n_links`` links."""
        if Ts <= 0:
            raise ValueError(f"Ts: must be positive, got {Ts}")
        rate = RATE_HEADROOM / Ts if realtime else LOCKSTEP_TICK_RATE
        return cls(n_links=n_links, tick_rate=rate, n_ticks=n_ticks, central=central, plans_per_tick=plans_per_tick)

    def _max_buckets(self) -> int:
        return 8 * self.n_links + 64

    def _budget(self, key: str) -> tuple[str, str, float] | None:
        # keys repeat (a few per link): remember the answer, but never grow without bound
        b = self._keys.get(key, False)
        if b is False:
            b = budget_of(key, self.central, self.plans_per_tick)
            if len(self._keys) < 4 * self._max_buckets():
                self._keys[key] = b
        return b  # type: ignore[return-value]

    def over_budget(self, key: str, now: float) -> str | None:
        budget = self._budget(key)
        if budget is None:
            self.refused["unknown"] = self.refused.get("unknown", 0) + 1
            return "unknown"
        name, sender, per_tick = budget
        b = self._buckets.get(name)
        if b is None:
            if len(self._buckets) >= self._max_buckets():  # buckets outside the run share one
                name, sender = "other", "other"
                b = self._buckets.get(name)
            if b is None:
                b = self._buckets[name] = TokenBucket.full(
                    per_tick * self.tick_rate + EVENT_RATE, per_tick * BURST_TICKS + EVENT_BURST, now
                )
        if b.take(now):
            return None
        self.refused[sender] = self.refused.get(sender, 0) + 1
        return sender

    def triage(self, key: str, data: bytes, wanted: Callable[[int], bool] | None = None) -> bool:
        """For a sample over budget: True if it is the first on ``key`` for its tick, and wanted.

        ``wanted(k)`` is the receiver's own window (e.g. an agent's current tick); without it
        every tick of the run is wanted. Each (key, tick) passes at most once, so the samples
        a flood gets through are bounded by the run's length, whatever the flood. A ``plan`` key
        carries :attr:`plans_per_tick` honest messages a tick, told apart by their ``iteration``
        (``0 .. plans_per_tick - 1``): there each (key, tick, iteration) passes at most once, so a
        flood of copies of one iterate cannot take the place of the next, and an iteration outside
        that range never passes.
        """
        is_plan = _rest(key)[-1:] == [PLAN_TOPIC]
        k, q = peek_ints(data, "k", "iteration") if is_plan else (peek_tick(data), 0)
        if k is None or not 0 <= k <= self.n_ticks or (wanted is not None and not wanted(k)):
            return False
        slots = max(1, self.plans_per_tick) if is_plan else 1
        if q is None or not 0 <= q < slots:
            return False
        seen = self._seen.get(key)
        if seen is None:
            if len(self._seen) >= self._max_buckets():
                return False
            seen = self._seen[key] = bytearray((self.n_ticks + 1) * slots)
        at = k * slots + q
        if seen[at]:
            return False
        seen[at] = 1
        return True
