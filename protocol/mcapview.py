"""What the JSON views of a recording are (no zenoh): their topics, their JSON, their times, and the
``foxglove.Log`` of run events and node log records on ``/log``. The recorder
(:mod:`~rdlmpc.protocol.mcaplog`) writes them, the live view (``launch/live.py``) serves the same.
"""

from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING

from .fields import ProtocolError
from .keys import ROOT, VERSION_CHUNK, key_for
from .messages import NodeLog, RunEvent, decode_any
from .wire import Message

if TYPE_CHECKING:
    from ..plant.system import System

__all__ = [
    "UNITS_KEY",
    "view_units",
    "recorded_view_units",
    "REJECTED_TOPIC",
    "LOG_CHANNEL_TOPIC",
    "LOG_SCHEMA",
    "LOG_SCHEMA_NAME",
    "view_topic",
    "decode_checked",
    "view_json",
    "sim_time",
    "lockstep_time",
    "tick_time",
    "log_json",
    "foxglove_level",
]

REJECTED_TOPIC = "/rejected"
LOG_CHANNEL_TOPIC = "/log"
#: The schema name of the records on :data:`LOG_CHANNEL_TOPIC`: Foxglove's log message, which its log panel shows.
LOG_SCHEMA_NAME = "foxglove.Log"
#: Foxglove's log message, as JSON Schema (https://docs.foxglove.dev/docs/sdk/schemas/log)
LOG_SCHEMA = {
    "title": LOG_SCHEMA_NAME,
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "Timestamp of log message",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "level": {
            "type": "integer",
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": t, "const": i}
                for i, t in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}
LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5
#: run events that say something went wrong (the others are INFO)
_WARNING_EVENTS = frozenset(
    {"peer_down", "liveliness_lost", "heartbeat_stale", "restarted", "synchronised", "topology_refused"}
)
_ERROR_EVENTS = frozenset({"failed", "died"})


#: The view channel's metadata entry that holds its arrays' units (:func:`view_units`).
UNITS_KEY = "units"


def view_units(system: "System") -> dict[str, str]:
    """The units of the system-shaped arrays of each view topic, as the system declares them
    (``Agent.state_units``, ``input_units``, ``output_units``; ``""``: not declared): ``topic ->``
    a JSON object ``{field: [unit of each entry]}``, the value of the channel's :data:`UNITS_KEY`
    metadata (in the recording and in the live view)."""
    xs = [u for a in system.agents for u in a.state_units]
    us = [u for a in system.agents for u in a.input_units]
    ys = [u for a in system.agents for u in a.output_units]
    out = {"/plant/truth": {"x": xs, "w": xs, "v_noise": ys}, "/plant/stats": {"u_applied": us}}
    for i, a in enumerate(system.agents):
        out[f"/link/{i}/measurement"] = {"y": list(a.output_units)}
        out[f"/link/{i}/estimate"] = {"x_prior": list(a.state_units), "innovation": list(a.output_units)}
        out[f"/link/{i}/control"] = {"u": list(a.input_units)}
        out[f"/link/{i}/certificate"] = {"x_hat": list(a.state_units)}
    return {topic: json.dumps(fields) for topic, fields in out.items()}


def recorded_view_units(metadata: dict) -> dict[str, str]:
    """:func:`view_units` of the system a recording's ``rdlmpc.config`` metadata holds; ``{}`` without one."""
    text = metadata.get("rdlmpc.config", {}).get("json")
    if not text:
        return {}
    from .config import from_dict  # the config imports the maths, which this module's readers need not

    return view_units(from_dict(json.loads(text)).system_spec)


def view_topic(key: str) -> str:
    """The JSON view's topic of Zenoh key ``key``: ``/`` + the key after ``rdlmpc/<run>/v1``.

    Stable across runs (a saved Foxglove layout keeps working); a key outside that layout
    keeps its whole name.
    """
    parts = key.split("/")
    if len(parts) > 3 and parts[0] == ROOT and parts[2] == VERSION_CHUNK:
        return "/" + "/".join(parts[3:])
    return "/" + key


def decode_checked(key: str, payload: bytes, *, run: str | None = None, n_links: int | None = None) -> Message:
    """The message of a sample received on ``key``; ProtocolError if it does not decode strictly or
    does not belong on ``key`` (a message is valid only on its own key)."""
    msg = decode_any(payload, run=run, n_links=n_links)
    expected = key_for(msg)
    if expected != key:
        raise ProtocolError("key", f"expected {expected!r}, got {key!r}")
    return msg


def view_json(msg: Message) -> bytes:
    """The JSON view of ``msg`` (its :meth:`to_json_dict`, NaN/Inf as null), as recorded on :func:`view_topic`."""
    return json.dumps(msg.to_json_dict(), allow_nan=False).encode()


def sim_time(sim_clock: tuple[int, float], k: int) -> int:
    """Simulated time [ns] of tick ``k`` on the lockstep clock ``(t0_ns, Ts)`` (module notes: Times)."""
    t0, Ts = sim_clock
    return t0 + round(max(k, 0) * Ts * 1e9)


def lockstep_time(sim_clock: tuple[int, float], msg: Message, newest: int | None) -> int:
    """``log_time`` of ``msg`` on the lockstep clock, ``newest`` being the newest tick's time so far:
    its tick's time; a node log record's never before ``newest`` (module notes: Times)."""
    return tick_time(sim_clock, type(msg), msg.k, newest)


def tick_time(sim_clock: tuple[int, float], cls: type[Message], k: int, newest: int | None) -> int:
    """:func:`lockstep_time` of a message known by its type and tick only (the recorder's raw path)."""
    t = sim_time(sim_clock, k)
    return max(t, newest) if cls is NodeLog and newest is not None else t


def log_json(msg: RunEvent | NodeLog, t_ns: int) -> bytes:
    """A run event or a node's log record as a foxglove.Log (JSON, :data:`LOG_SCHEMA`), as recorded
    on :data:`LOG_CHANNEL_TOPIC`."""
    if isinstance(msg, NodeLog):
        level, text, file, line = foxglove_level(msg.level), msg.text, msg.file, msg.line
    else:
        # the counters shown as they read before they had their own field: ``stopped: {...}``
        said = " ".join(p for p in (msg.detail, json.dumps(msg.counters) if msg.counters else "") if p)
        level, text, file, line = _log_level(msg.event), f"{msg.event}: {said}" if said else msg.event, "", 0
    return json.dumps(
        {
            "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
            "level": level,
            "message": text,
            "name": msg.node,
            "file": file,
            "line": line,
        }
    ).encode()


def foxglove_level(levelno: int) -> int:
    """foxglove.LogLevel of a Python logging level: a level between two named ones takes the lower."""
    for floor, level in (
        (logging.CRITICAL, LOG_FATAL),
        (logging.ERROR, LOG_ERROR),
        (logging.WARNING, LOG_WARNING),
        (logging.INFO, LOG_INFO),
        (logging.DEBUG, LOG_DEBUG),
    ):
        if levelno >= floor:
            return level
    return 0  # UNKNOWN


def _log_level(event: str) -> int:
    if event in _ERROR_EVENTS or event.startswith("log.error"):
        return LOG_ERROR
    if event in _WARNING_EVENTS or event.startswith("log.warning"):
        return LOG_WARNING
    return LOG_INFO
