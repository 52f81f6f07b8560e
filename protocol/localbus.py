"""Messages between the agents of one host process, handed over in process (``--agents-per-process K``).

A host runs K agents, each with its own :class:`~rdlmpc.protocol.transport.NodeTransport` and Zenoh
session. Without this bus an agent's Estimate reached a co-hosted neighbour as any remote one does:
encoded, through the router over loopback TCP, received on a Zenoh thread (which waits for the GIL)
and decoded strictly. With it, the publishing transport still puts the message on Zenoh once (for the
recorder and for neighbours in other processes), and hands the message itself to the co-hosted
subscribers of its key, which do not subscribe to that key over Zenoh at all.

What a co-hosted message is spared, and why that is sound: the strict decode and the receipt checks
(envelope, key against content, sizes, rate limit) exist because a sample from the network may be
malformed or forged; a message built by an agent of this process, by the same code, is neither. What
it is not spared is what depends on the receiver's state: the receiver's window (a stale tick is
refused and counted exactly as over Zenoh). A message is immutable (every array is copied when it is
built and is read-only), so the co-hosted receivers share the sender's object and no agent can change
what another holds. Its values are those the decode of the sent bytes would give (msgpack carries every
float64 exactly), so a lockstep run is the same run bit for bit.

The bus is off where the wire path itself is under test: a process with a fault injector
(``RDLMPC_FAULTS``) uses Zenoh for everything.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from .keys import agent_node, parse_key
from .wire import Message

#: One co-hosted subscription: what the receiving transport does with a message for it.
Deliver = Callable[[Message], None]


#: Link topics the plant publishes: every other ``link/<i>/...`` key is agent i's (the router's ACL).
PLANT_LINK_TOPICS = ("measurement",)


def sender_of(key: str) -> str | None:
    """The agent that publishes on the exact ``key`` (``link/<i>/estimate`` is ``agent-i``'s), else None."""
    try:
        info = parse_key(key)
    except ValueError:
        return None  # a wildcard or another run's key: not one agent's
    if info.kind != "link" or info.topic in PLANT_LINK_TOPICS or info.link is None:
        return None
    return agent_node(info.link)


class LocalBus:
    """The co-hosted subscriptions of one host process, by exact key.

    ``nodes``: the nodes this process hosts; a key one of them publishes on is delivered here (a key's
    node is its sender, as the ACL makes it on the wire). Subscriptions are made while the agents start,
    deliveries happen from their loops: a lock guards the map, and a delivery reads a snapshot of it.
    """

    def __init__(self, nodes: set[str] | frozenset[str]) -> None:
        self.nodes = frozenset(nodes)
        self._subs: dict[str, tuple[Deliver, ...]] = {}
        self._lock = threading.Lock()

    def carries(self, key: str) -> bool:
        """Whether the messages on ``key`` reach this process's subscribers here (its sender is co-hosted)."""
        return sender_of(key) in self.nodes

    def subscribe(self, key: str, deliver: Deliver) -> None:
        with self._lock:
            self._subs[key] = self._subs.get(key, ()) + (deliver,)

    def publish(self, key: str, msg: Message) -> int:
        """``msg`` (immutable: shared, not copied) to every co-hosted subscriber of ``key``; returns how many."""
        subs = self._subs.get(key, ())  # a tuple, replaced whole under the lock: safe to read without it
        for deliver in subs:
            deliver(msg)
        return len(subs)


__all__ = ["LocalBus", "PLANT_LINK_TOPICS", "sender_of"]
