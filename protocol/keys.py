"""Zenoh key expressions of one rdlmpc run.

Layout (``<p>`` = ``rdlmpc/<run>/v1``)::

    <p>/link/<i>/{measurement,estimate,control,certificate,heartbeat}
    <p>/plant/{truth,stats,heartbeat}
    <p>/central/{certificate,heartbeat}      (the central controller, link -1)
    <p>/node/<node>/heartbeat                (other nodes, e.g. the recorder)
    <p>/node/<node>/events                   (every node's run events; the key names the sender)
    <p>/node/<node>/log                      (every node's WARNING-and-above log records)
    @rdlmpc_lv/<run>/<node>                  (liveliness tokens, under a reserved root)

The run id in every key keeps two runs on one machine apart; the version chunk
``v1`` lets a reader refuse what it cannot read. Every chunk is an ordinary one, so a
generic subscriber or storage on ``rdlmpc/**`` sees every run's data (a chunk starting
with ``@`` is verbatim: no wildcard matches it). The liveliness tokens live apart, under
the verbatim root ``@rdlmpc_lv`` (as rmw_zenoh keeps its under ``@ros2_lv``), so that
such a subscriber or a liveliness query on ``rdlmpc/**`` never mixes them with data.
Pure string handling: no zenoh.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from .fields import ProtocolError, validate_node, validate_run
from .messages import (
    Certificate,
    Control,
    Estimate,
    Heartbeat,
    Measurement,
    NodeLog,
    Plan,
    PlantStats,
    PlantTruth,
    RunEvent,
)
from .plugplay import TOPOLOGY_TYPES, TopologyReport
from .wire import Message

__all__ = [
    "ROOT",
    "VERSION_CHUNK",
    "LIVELINESS_ROOT",
    "LINK_TOPICS",
    "PLANT_TOPICS",
    "CENTRAL_TOPICS",
    "EVENTS_TOPIC",
    "LOG_TOPIC",
    "KeyInfo",
    "run_prefix",
    "all_keys",
    "link_key",
    "link_wildcard",
    "plant_key",
    "central_key",
    "heartbeat_key",
    "events_key",
    "log_key",
    "report_key",
    "request_key",
    "REQUEST_TOPIC",
    "LAUNCHER_SOURCE",
    "alive_key",
    "alive_all",
    "key_for",
    "parse_key",
    "key_node",
    "message_type_for_key",
    "agent_node",
]

ROOT = "rdlmpc"
VERSION_CHUNK = "v1"
LIVELINESS_ROOT = "@rdlmpc_lv"
LINK_TOPICS = ("measurement", "estimate", "plan", "control", "certificate", "heartbeat")
PLANT_TOPICS = ("truth", "stats", "heartbeat", *(t.TOPIC for t in TOPOLOGY_TYPES))
CENTRAL_TOPICS = ("certificate", "heartbeat")
EVENTS_TOPIC = "events"
#: a node's log records: a key of their own beside the events, so that a burst of warnings
#: spends its own rate budget, never the life-cycle events' (protocol/ratelimit.py)
LOG_TOPIC = NodeLog.TOPIC
#: A request to change the topology from outside the plant (plug and play): only the launcher's is obeyed.
REQUEST_TOPIC = "topology_request"
#: ``TopologyRequest.source`` of the launcher's own request (on its key); the plant's announcement of it says
#: ``request`` (on the plant's key).
LAUNCHER_SOURCE = "launcher"
#: An agent's report on a change of the topology (plug and play), on its own key.
REPORT_TOPIC = "topology_report"
_NODE_TOPICS = ("heartbeat", EVENTS_TOPIC, LOG_TOPIC, REQUEST_TOPIC, REPORT_TOPIC)
_AGENT_RE = re.compile(r"agent-(0|[1-9][0-9]{0,8})")
_INDEX_RE = re.compile(r"0|[1-9][0-9]{0,8}")  # canonical decimal, no sign/padding

_LINK_TYPES: dict[str, type[Message]] = {
    "measurement": Measurement,
    "estimate": Estimate,
    "plan": Plan,
    "control": Control,
    "certificate": Certificate,
    "heartbeat": Heartbeat,
}
_PLANT_TYPES: dict[str, type[Message]] = {
    "truth": PlantTruth,
    "stats": PlantStats,
    "heartbeat": Heartbeat,
    **{t.TOPIC: t for t in TOPOLOGY_TYPES},
}


class KeyInfo(NamedTuple):
    """Parsed key: ``kind`` is link, plant, central, node, events or alive."""

    run: str
    kind: str
    link: int | None  # link index; -1 under central; None otherwise
    topic: str


def run_prefix(run: str) -> str:
    """``rdlmpc/<run>/v1``."""
    return f"{ROOT}/{validate_run(run)}/{VERSION_CHUNK}"


def all_keys(run: str) -> str:
    """``rdlmpc/<run>/v1/**``: everything of one run (the recorder's subscription)."""
    return f"{run_prefix(run)}/**"


def _check_link(link: object) -> int:
    if not isinstance(link, int) or isinstance(link, bool) or link < 0:
        raise ProtocolError("link", f"expected int >= 0, got {link!r}")
    return link


def _check_topic(topic: str, topics: tuple[str, ...]) -> str:
    if topic not in topics:
        raise ProtocolError("topic", f"expected one of {topics}, got {topic!r}")
    return topic


def link_key(run: str, link: int, topic: str) -> str:
    """``rdlmpc/<run>/v1/link/<link>/<topic>``."""
    return f"{run_prefix(run)}/link/{_check_link(link)}/{_check_topic(topic, LINK_TOPICS)}"


def link_wildcard(run: str, topic: str) -> str:
    """``rdlmpc/<run>/v1/link/*/<topic>``: one topic of every link."""
    return f"{run_prefix(run)}/link/*/{_check_topic(topic, LINK_TOPICS)}"


def plant_key(run: str, topic: str) -> str:
    """``rdlmpc/<run>/v1/plant/<topic>``."""
    return f"{run_prefix(run)}/plant/{_check_topic(topic, PLANT_TOPICS)}"


def central_key(run: str, topic: str) -> str:
    """``rdlmpc/<run>/v1/central/<topic>``."""
    return f"{run_prefix(run)}/central/{_check_topic(topic, CENTRAL_TOPICS)}"


def agent_node(link: int) -> str:
    """Node name of the agent of `link`: ``agent-<link>``."""
    return f"agent-{_check_link(link)}"


def heartbeat_key(run: str, node: str) -> str:
    """Heartbeat key of a node.

    ``agent-<i>`` publishes under ``link/<i>``, ``plant`` and ``central``
    under their own kind, any other node under ``node/<node>``.
    """
    validate_node(node)
    m = _AGENT_RE.fullmatch(node)
    if m:
        return link_key(run, int(m.group(1)), "heartbeat")
    if node == "plant":
        return plant_key(run, "heartbeat")
    if node == "central":
        return central_key(run, "heartbeat")
    return f"{run_prefix(run)}/node/{node}/heartbeat"


def events_key(run: str, node: str) -> str:
    """``rdlmpc/<run>/v1/node/<node>/events``: ``node``'s run events.

    The key names the sender, so the router's access-control list can let each node publish
    only its own (:mod:`rdlmpc.protocol.security`), and a receiver knows who spoke from the key.
    """
    return f"{run_prefix(run)}/node/{validate_node(node)}/{EVENTS_TOPIC}"


def request_key(run: str, node: str) -> str:
    """``rdlmpc/<run>/v1/node/<node>/topology_request``: ``node``'s requests to change the run's topology
    (:class:`~rdlmpc.protocol.plugplay.TopologyRequest`). The access-control list lets only ``node`` put there;
    the plant obeys the launcher's alone and refuses, counted, any other's."""
    return f"{run_prefix(run)}/node/{validate_node(node)}/{REQUEST_TOPIC}"


def report_key(run: str, node: str) -> str:
    """``rdlmpc/<run>/v1/node/<node>/topology_report``: agent ``node``'s reports on a change of the topology
    (:class:`~rdlmpc.protocol.plugplay.TopologyReport`), under ``node/<node>/**`` like its events."""
    return f"{run_prefix(run)}/node/{validate_node(node)}/{REPORT_TOPIC}"


def log_key(run: str, node: str) -> str:
    """``rdlmpc/<run>/v1/node/<node>/log``: ``node``'s log records (:class:`NodeLog`); like its
    events, under ``node/<node>/**``, which the access-control list lets only ``node`` publish on."""
    return f"{run_prefix(run)}/node/{validate_node(node)}/{LOG_TOPIC}"


def alive_key(run: str, node: str) -> str:
    """Liveliness token ``@rdlmpc_lv/<run>/<node>``."""
    return f"{LIVELINESS_ROOT}/{validate_run(run)}/{validate_node(node)}"


def alive_all(run: str) -> str:
    """``@rdlmpc_lv/<run>/*``: the liveliness tokens of every node."""
    return f"{LIVELINESS_ROOT}/{validate_run(run)}/*"


def key_for(msg: Message) -> str:
    """Key expression on which `msg` is published.

    Parameters
    ----------
    msg : Message

    Returns
    -------
    str
    """
    run = msg.run
    if isinstance(msg, Certificate):
        if msg.link == -1:
            return central_key(run, "certificate")
        return link_key(run, msg.link, "certificate")
    if isinstance(msg, (Measurement, Estimate, Plan, Control)):
        return link_key(run, msg.link, msg.TOPIC)
    if isinstance(msg, TOPOLOGY_TYPES[0]) and msg.source == LAUNCHER_SOURCE:
        return request_key(run, "launcher")
    if isinstance(msg, TopologyReport):
        return report_key(run, msg.node)
    if isinstance(msg, (PlantTruth, PlantStats, *TOPOLOGY_TYPES)):
        return plant_key(run, msg.TOPIC)
    if isinstance(msg, Heartbeat):
        return heartbeat_key(run, msg.node)
    if isinstance(msg, RunEvent):
        return events_key(run, msg.node)
    if isinstance(msg, NodeLog):
        return log_key(run, msg.node)
    raise ProtocolError("key", f"no key for {type(msg).__name__}")


def parse_key(key: str, run: str | None = None) -> KeyInfo:
    """Parse an rdlmpc key expression (a concrete key, no wildcards).

    Parameters
    ----------
    key : str
    run : str, optional
        Reject keys of another run.

    Returns
    -------
    KeyInfo
        ``(run, kind, link, topic)``; for ``alive`` keys the topic is
        ``"alive"`` and :func:`key_node` gives the node.

    Raises
    ------
    ProtocolError
        Foreign root, run or version, or an unknown layout.
    """
    if not isinstance(key, str):
        raise ProtocolError("key", f"expected str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == LIVELINESS_ROOT:
        key_run = validate_run(parts[1], "key.run")
        if run is not None and key_run != run:
            raise ProtocolError("key.run", f"expected run {run!r}, got {key_run!r}")
        node = validate_node(parts[2], "key.node")
        m = _AGENT_RE.fullmatch(node)
        link = int(m.group(1)) if m else (-1 if node == "central" else None)
        return KeyInfo(key_run, "alive", link, "alive")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ProtocolError("key", f"not an rdlmpc key: {key!r}")
    key_run = validate_run(parts[1], "key.run")
    if parts[2] != VERSION_CHUNK:
        raise ProtocolError("key", f"unsupported version chunk {parts[2]!r} in {key!r}, expected {VERSION_CHUNK!r}")
    if run is not None and key_run != run:
        raise ProtocolError("key.run", f"expected run {run!r}, got {key_run!r}")
    rest = parts[3:]
    kind = rest[0]
    if kind == "link" and len(rest) == 3:
        if not _INDEX_RE.fullmatch(rest[1]):
            raise ProtocolError("key", f"invalid link index {rest[1]!r} in {key!r}")
        if rest[2] in LINK_TOPICS:
            return KeyInfo(key_run, "link", int(rest[1]), rest[2])
    elif kind == "plant" and len(rest) == 2 and rest[1] in PLANT_TOPICS:
        return KeyInfo(key_run, "plant", None, rest[1])
    elif kind == "central" and len(rest) == 2 and rest[1] in CENTRAL_TOPICS:
        return KeyInfo(key_run, "central", -1, rest[1])
    elif kind == "node" and len(rest) == 3 and rest[2] in _NODE_TOPICS:
        validate_node(rest[1], "key.node")
        return KeyInfo(key_run, "node", None, rest[2])
    raise ProtocolError("key", f"unknown key layout {key!r}")


def key_node(key: str) -> str | None:
    """Node behind a heartbeat, events, log or liveliness key, else None."""
    info = parse_key(key)
    parts = key.split("/")
    if info.kind == "alive":
        return parts[2]
    if info.kind == "node":
        return parts[4]
    if info.topic != "heartbeat":
        return None
    if info.kind == "link":
        return agent_node(info.link)  # type: ignore[arg-type]
    return info.kind  # plant, central


def message_type_for_key(key: str) -> type[Message] | None:
    """Message type carried on `key` (None for liveliness keys)."""
    info = parse_key(key)
    if info.kind == "link":
        return _LINK_TYPES[info.topic]
    if info.kind == "plant":
        return _PLANT_TYPES[info.topic]
    if info.kind == "central":
        return Certificate if info.topic == "certificate" else Heartbeat
    if info.kind == "node":
        return {
            EVENTS_TOPIC: RunEvent,
            LOG_TOPIC: NodeLog,
            REQUEST_TOPIC: TOPOLOGY_TYPES[0],
            REPORT_TOPIC: TopologyReport,
        }.get(info.topic, Heartbeat)
    return None
