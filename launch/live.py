"""The live view: a run's channels over the Foxglove WebSocket protocol (``rdlmpc run --live [PORT]``).

A node of its own, not a part of the recorder: it subscribes ``rdlmpc/<run>/v1/**`` as the
read-only ``monitor`` user (:mod:`~rdlmpc.protocol.security`: the access-control list lets that
user subscribe and nothing else) and serves every valid sample's JSON view with
`foxglove-sdk <https://docs.foxglove.dev/docs/sdk>`_ (the ``live`` extra), on the same stable
topics, schemas and times as the recording (:func:`~rdlmpc.protocol.mcaplog.view_topic`,
``<SCHEMA>.json`` from ``json_schema(view=True)``, run events and node log records as ``foxglove.Log`` on ``/log``;
lockstep time is simulated time), so ``docs/foxglove/paper.json`` works live as on a file.

Why a process and not a thread of the recorder (``docs/foxglove/README.md``): the recorder is
the one node that must never drop a sample, and every microsecond it holds the GIL delays its
Zenoh callback; a WebSocket server (its own Tokio threads, one more JSON copy per sample, a
slow browser's backlog) has no business there. Here a viewer that falls behind costs only
this process: the queue between the Zenoh callback and the server is bounded
(:data:`QUEUE_LIMIT`) and drops its oldest entries, counted, since the view may lose samples
and the recording may not. The recorder's code does not change with ``--live``, and without
``--live`` nothing imports ``foxglove`` (``tests/test_live.py`` checks both).

Every channel of the run is advertised before the server listens (:func:`run_channels`: the run's nodes,
and so its keys, follow from the config), so a client that connects before the run starts gets every
message from the first; a channel made on first use was advertised with its first message, which no
client could then have subscribed to.

The subprotocol is ``foxglove.sdk.v1`` (and ``foxglove.sdk.v1.1``), the only ones foxglove-sdk 0.30
accepts: a client that offers only the older ``foxglove.websocket.v1`` gets HTTP 400 at the handshake,
and the SDK has no option to accept it (``tests/test_edges.py`` pins the refusal).

Read-only: the server advertises no capability (no client publishing, services, parameters
or assets), and its Zenoh session could not publish if it tried (``monitor`` user).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter, deque
from typing import Any

import zenoh
from mcap.well_known import MessageEncoding, SchemaEncoding

from ..protocol.config import RunConfig
from ..protocol.keys import (
    CENTRAL_TOPICS,
    LINK_TOPICS,
    PLANT_TOPICS,
    all_keys,
    central_key,
    events_key,
    heartbeat_key,
    link_key,
    log_key,
    message_type_for_key,
    plant_key,
)
from ..protocol.mcapview import (
    LOG_CHANNEL_TOPIC,
    LOG_SCHEMA,
    LOG_SCHEMA_NAME,
    UNITS_KEY,
    decode_checked,
    lockstep_time,
    log_json,
    view_json,
    view_topic,
    view_units,
)
from ..protocol.messages import NodeLog, RunEvent
from ..protocol.nodes import RECORDER, controllers
from ..protocol.security import LAUNCHER, client_extra, credentials_from_env
from ..protocol.signals import shutdown_signals
from ..protocol.wire import Message
from ..protocol.zenohcfg import client_config

log = logging.getLogger("rdlmpc")

#: Samples waiting between the Zenoh callback and the server; past this the oldest are dropped.
QUEUE_LIMIT = 100_000
#: Messages the SDK buffers per WebSocket client before it drops that client's oldest.
CLIENT_BACKLOG = 4096
#: What the live node writes to its log once it listens (``rdlmpc run`` shows the URL itself).
LISTENING = "live view on ws://"


#: What the controllers of each kind send on a link's keys (the plant sends the measurements).
_AGENT_LINK_TOPICS = tuple(t for t in LINK_TOPICS if t != "measurement")


def run_channels(cfg: RunConfig, run: str) -> list[tuple[str, type[Message]]]:
    """``(key, message type)`` of every key the run's nodes send on, the plant's, the controllers',
    the recorder's and the launcher's (their run events and log records), in a stable order."""
    n = cfg.n_agents
    central = cfg.run.method.centralized
    keys = [link_key(run, i, "measurement") for i in range(n)] + [plant_key(run, t) for t in PLANT_TOPICS]
    if central:
        keys += [link_key(run, i, "control") for i in range(n)] + [central_key(run, t) for t in CENTRAL_TOPICS]
    else:
        keys += [link_key(run, i, t) for i in range(n) for t in _AGENT_LINK_TOPICS]
    keys.append(heartbeat_key(run, RECORDER))  # the plant's and the controllers' are among their topics above
    for node in ("plant", *controllers(n, central), RECORDER, LAUNCHER):
        keys += [events_key(run, node), log_key(run, node)]
    return [(key, message_type_for_key(key)) for key in keys]


def _schema(foxglove: Any, name: str, schema: dict) -> Any:
    return foxglove.Schema(name=name, encoding=SchemaEncoding.JSONSchema, data=json.dumps(schema).encode())


class LiveView:
    """The Foxglove channels of one run: :meth:`advertise` makes them all at once (before the server
    listens); a key that is not among them (none of a run's) gets its channel on first use."""

    def __init__(
        self,
        foxglove: Any,
        run: str,
        n_links: int,
        sim_clock: tuple[int, float] | None,
        context: Any = None,
        units: dict[str, str] | None = None,
    ) -> None:
        self._fg, self._context = foxglove, context  # context: the SDK's (None: its global one)
        self._units = units or {}  # topic -> its arrays' units (view_units), as the recording's channels have them
        self._run, self._n_links, self._sim_clock = run, n_links, sim_clock
        self._sim_now: int | None = None
        self._channels: dict[str, Any] = {}
        self.counts: Counter[str] = Counter()  # served, invalid (not decoding: not shown live)

    def _channel(self, topic: str, schema_name: str, schema: dict, of: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fg.Channel(
                topic,
                schema=_schema(self._fg, schema_name, schema),
                message_encoding=MessageEncoding.JSON,
                metadata={"view_of": of, **self._unit_entry(topic)},
                context=self._context,
            )
        return ch

    def advertise(self, channels: list[tuple[str, type[Message]]]) -> list[str]:
        """A channel for each ``(key, message type)`` (:func:`run_channels`) and the log's; their topics."""
        for key, cls in channels:
            self._channel(view_topic(key), cls.SCHEMA + ".json", cls.json_schema(view=True), key)
        self._channel(LOG_CHANNEL_TOPIC, LOG_SCHEMA_NAME, LOG_SCHEMA, "")
        return list(self._channels)

    def _unit_entry(self, topic: str) -> dict[str, str]:
        return {UNITS_KEY: self._units[topic]} if topic in self._units else {}

    def publish(self, key: str, payload: bytes, received_ns: int) -> None:
        try:
            msg: Message = decode_checked(key, payload, run=self._run, n_links=self._n_links)
            view = view_json(msg)
        except Exception:  # noqa: BLE001 - anything undecodable: the recording keeps it, the view skips it
            self.counts["invalid"] += 1
            return
        t = received_ns
        if self._sim_clock is not None:
            t = lockstep_time(self._sim_clock, msg, self._sim_now)
            self._sim_now = max(self._sim_now or t, t)
        cls = type(msg)
        self._channel(view_topic(key), cls.SCHEMA + ".json", cls.json_schema(view=True), key).log(view, log_time=t)
        if isinstance(msg, (RunEvent, NodeLog)):
            self._channel(LOG_CHANNEL_TOPIC, LOG_SCHEMA_NAME, LOG_SCHEMA, "").log(log_json(msg, t), log_time=t)
        self.counts["served"] += 1


def run_live(
    cfg: RunConfig, run: str, connect: list[str], *, host: str, port: int, zenoh_config: str | None = None
) -> int:
    """Serve the run's views on ``ws://host:port`` until SIGINT/SIGTERM."""
    try:
        import foxglove  # the optional extra: imported here only, never by a run without --live
    except ImportError:
        log.error("--live needs foxglove-sdk: pip install 'rdlmpc[live]'")
        return 2
    creds = credentials_from_env()  # the launcher gives this node the monitor's credentials
    conf = client_config(connect, zenoh_config_file=zenoh_config, extra=client_extra(*creds) if creds else None)
    inbox: deque[tuple[str, bytes, int]] = deque(maxlen=QUEUE_LIMIT)  # full: the oldest go (counted below)
    wake = threading.Event()
    dropped = [0]
    sim_clock = (time.time_ns(), cfg.run.Ts) if cfg.run.mode == "lockstep" else None
    view = LiveView(foxglove, run, cfg.n_agents, sim_clock, units=view_units(cfg.system_spec))
    view.advertise(run_channels(cfg, run))  # before the server listens: a client sees them all at connect

    def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: as little as possible (as the recorder's)
        if len(inbox) == QUEUE_LIMIT:
            dropped[0] += 1
        inbox.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        wake.set()

    # No capabilities: clients may subscribe, nothing else (no publishing, services, parameters).
    server = foxglove.start_server(
        name=f"rdlmpc {run}", host=host, port=port, capabilities=[], message_backlog_size=CLIENT_BACKLOG
    )
    try:
        with shutdown_signals(raise_on_repeat=False) as stop, zenoh.open(conf) as session:
            sub = session.declare_subscriber(all_keys(run), on_sample)
            log.info(
                "%s%s:%d (run %s; Foxglove: Open connection, Foxglove WebSocket)", LISTENING, host, server.port, run
            )
            while not stop.is_set():
                wake.wait(0.25)
                wake.clear()
                while inbox:
                    view.publish(*inbox.popleft())
            sub.undeclare()
    finally:
        server.stop()
    log.info(
        "live view stopped: %d served, %d not decoding, %d dropped (viewer behind)",
        view.counts["served"],
        view.counts["invalid"],
        dropped[0],
    )
    return 0


__all__ = ["LiveView", "run_channels", "run_live"]
