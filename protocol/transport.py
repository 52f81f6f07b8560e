"""What every node process shares: a Zenoh session, typed publish/subscribe, counters, heartbeat.

A node opens one :class:`NodeTransport` (a context manager, so the session is always
closed: a Zenoh session with callbacks hangs the interpreter at exit otherwise). Incoming
samples are decoded strictly in the Zenoh callback with the one message definition of
:mod:`rdlmpc.protocol.messages`; a bad one is counted under ``rejected.<field>``, logged
(rate-limited) and dropped, so it never reaches the estimator or the controller and never
raises in the node. Good ones land in :attr:`NodeTransport.inbox`, which the node's main
loop drains: all control logic runs in one thread.

Peers are watched by :class:`~rdlmpc.protocol.peers.PeerMonitor` (a node is *up* while its liveliness
token is alive and its heartbeat is fresh), which :meth:`NodeTransport.monitor` makes.

Test-only fault injection: ``RDLMPC_FAULTS='{"drop": 0.1, "delay_ms": 5, "keys": "estimate",
"seed": 1}'`` makes the receive path drop (probability ``drop``) and delay (``delay_ms``) the
samples whose key contains ``keys``, before decoding (:mod:`rdlmpc.protocol.faults`, put in front of
the decoder only when it is set). It is read from the environment only, so
it never activates by accident; never set it in production.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from ..plant.validate import ConfigError
from .faults import FaultInjector
from .fields import ProtocolError
from .keys import (
    EVENTS_TOPIC,
    LOG_TOPIC,
    alive_key,
    heartbeat_key,
    key_for,
    key_node,
    log_key,
    message_type_for_key,
)
from .localbus import LocalBus
from .messages import MESSAGE_TYPES, Control, Estimate, Heartbeat, Measurement, NodeLog, Plan, RunEvent
from .nodelog import NodeLogHandler, speak_as, speaker
from .peers import PeerChange, PeerMonitor
from .periodic import PERIODIC, Job
from .ratelimit import RateLimits
from .security import CREDENTIALS_ENV, client_extra, credentials_from_env
from .wire import Message
from .zenohcfg import client_config, declare_ready, direct, wait_matching

#: Seconds without any router after which a node stops itself (the run cannot go on without it).
ROUTER_LOST_AFTER = 1.0

log = logging.getLogger("rdlmpc")


#: the counter of each type's messages sent, and of those handed over in process (protocol/localbus.py)
_SENT = {t: f"sent.{t.__name__}" for t in MESSAGE_TYPES}
_IN_PROCESS = {t: f"in_process.{t.__name__}" for t in MESSAGE_TYPES}
#: the types whose key is their run, their link and their type alone (:func:`~rdlmpc.protocol.keys.key_for`)
_KEYED_BY_LINK = frozenset((Measurement, Estimate, Plan, Control))

_FIELDS = {t.__name__: {"schema", "v", *(f.name for f in dataclasses.fields(t))} for t in MESSAGE_TYPES}


def reject_bucket(field: str) -> str:
    """The counter name (after ``rejected.``) of a rejection whose :class:`ProtocolError` names ``field``.

    A field the message type does not have (an unknown key sent by someone) is counted as
    ``<Type>.unknown_field``: counter names never come from the sender, so hostile input cannot
    grow the counters (and the heartbeats that carry them) without bound.
    """
    cls, dot, rest = field.partition(".")
    if not dot or cls not in _FIELDS:
        return field
    name = rest.split("[", 1)[0]
    return field if name in _FIELDS[cls] else f"{cls}.unknown_field"


def _key_node(key: str) -> str | None:
    try:
        return key_node(key)
    except ProtocolError:
        return None


#: ``RDLMPC_RATE_LIMITS=off`` in a node's environment turns the per-key rate limits off (to
#: measure what they cost or save: ``benchmarks/flood.py``); on by default.
RATE_LIMITS_ENV = "RDLMPC_RATE_LIMITS"


#: what every payload is: msgpack, with the message's schema name (``rdlmpc.Estimate``, ...)
WIRE_ENCODING = "application/msgpack"


def wire_encoding(cls: type[Message] | None) -> zenoh.Encoding:
    """The Zenoh encoding of a put of ``cls``: ``application/msgpack;<SCHEMA>``, so a generic
    subscriber or storage knows what it holds without decoding it."""
    base = zenoh.Encoding(WIRE_ENCODING)
    return base if cls is None else base.with_schema(cls.SCHEMA)


def limits_for(cfg: Any) -> RateLimits | None:
    """The per-key rate limits of the run ``cfg`` (a :class:`~rdlmpc.protocol.config.RunConfig`);
    ``None`` if :data:`RATE_LIMITS_ENV` turns them off."""
    if os.environ.get(RATE_LIMITS_ENV, "").strip().lower() in ("off", "0", "false", "no"):
        return None
    return RateLimits.for_run(
        cfg.n_agents,
        cfg.scenario.n_ticks,
        cfg.run.Ts,
        cfg.run.mode == "realtime",
        central=cfg.run.method.centralized,
        plans_per_tick=cfg.plans_per_tick,
    )


def setup_logging(node: str, level: int = logging.INFO, *, hosted: bool = False) -> None:
    """One line per record on stderr, prefixed with the node name (the supervisor keeps it).

    The WARNING-and-above records also go into the recording: :class:`NodeTransport` adds a
    :class:`~rdlmpc.protocol.nodelog.NodeLogHandler` to the root logger while its session is open.
    ``hosted``: a process of several nodes, ``node`` its name; each record is prefixed with the node
    its thread speaks for (:func:`~rdlmpc.protocol.nodelog.speak_as`), else with ``node``.
    """
    if not hosted:
        logging.basicConfig(level=level, format=f"%(asctime)s {node} %(levelname)s %(message)s", force=True)
        return
    logging.basicConfig(level=level, format="%(asctime)s %(rdlmpc_node)s %(levelname)s %(message)s", force=True)

    def name(record: logging.LogRecord) -> bool:
        record.rdlmpc_node = speaker() or node
        return True

    for h in logging.getLogger().handlers:
        h.addFilter(name)


#: How long a node keeps retrying to reach its router [s]: longer than an interactive client's
#: (zenohcfg.DEFAULT_CONNECT_TIMEOUT), because nodes start together, and on a loaded machine a
#: handshake can outlast that; a node that gives up is restarted and must resynchronise.
NODE_CONNECT_TIMEOUT = 20.0


class NodeTransport:
    """A node's Zenoh session and its typed endpoints.

    Parameters
    ----------
    node : str
        Node name (``plant``, ``agent-3``, ``central``, ``recorder``).
    run : str
        Run id; every key lives under ``rdlmpc/<run>/v1``.
    connect : list of str
        Router endpoints.
    n_links : int
        Chain size, for validating link indices and array sizes.
    zenoh_config : str, optional
        A Zenoh JSON5 config file to start from (TLS, access control).
    heartbeat_period : float
        Seconds between heartbeats (0: none).
    limits : RateLimits, optional
        Per-sender rate limits applied to every subscription before decoding
        (:mod:`~rdlmpc.protocol.ratelimit`); a refused sample is counted as
        ``rate_limited.<sender>``.
    hosted : bool
        This process hosts several nodes (``--agents-per-process``), each with its own transport: the
        credentials are this node's own (:func:`~rdlmpc.protocol.security.credentials_from_env` with the
        node), and the records logged in its callbacks and threads are marked as its
        (:func:`~rdlmpc.protocol.nodelog.speak_as`), so only its own reach its ``node/<name>/log``.
    """

    def __init__(
        self,
        node: str,
        run: str,
        connect: list[str],
        n_links: int,
        *,
        zenoh_config: str | None = None,
        heartbeat_period: float = 0.5,
        limits: RateLimits | None = None,
        hosted: bool = False,
        bus: LocalBus | None = None,
    ) -> None:
        self.node, self.run, self.n_links = node, run, n_links
        self.limits = limits
        self.hosted = hosted
        # given by the launcher, per node and per run (launch.security)
        creds = credentials_from_env(node=node if hosted else None)
        if creds is None and os.environ.get(CREDENTIALS_ENV):
            # the launcher gave this process credentials, none of them this node's: without them the router
            # would refuse the handshake, and the node would retry it until its connect timed out
            raise ConfigError(
                f"{CREDENTIALS_ENV}: {os.environ[CREDENTIALS_ENV]} holds no credentials for {node} "
                "(already read by this process, or not written for it by the launcher)"
            )
        self._conf = client_config(
            connect,
            zenoh_config_file=zenoh_config,
            connect_timeout=NODE_CONNECT_TIMEOUT,
            extra=client_extra(*creds) if creds else None,
        )
        #: what the callbacks deliver to the main loop; a SimpleQueue (in C: no Python lock or condition of its
        #: own) costs a fraction of a Queue per put and get (docs/performance.md)
        self.inbox: queue.SimpleQueue[Message | PeerChange] = queue.SimpleQueue()
        self.counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._by_link: dict[tuple, tuple[str, Any]] = {}  # (type, run, link): (key, publisher), see publish
        self._subs: list[Any] = []
        self._token: Any = None
        self._hb_period = heartbeat_period
        self._hb_stop = threading.Event()
        self._hb_job: Job | None = None
        self._hb_seq = 0
        self._hb_pub: tuple[str, Any] | None = None  # the heartbeat's key and publisher, found once
        self._lost_since: float | None = None
        self._last_log: dict[str, float] = {}
        self.session: zenoh.Session | None = None
        self.tick = 0  #: carried by the heartbeat (the node's current tick)
        self.faults = FaultInjector.from_env()  # None unless a test sets RDLMPC_FAULTS
        #: the co-hosted agents' bus (protocol/localbus.py); off where faults are injected on the wire path
        self.bus = bus if self.faults is None else None
        self._monitors: list[PeerMonitor] = []
        #: this node has sent its ``stopped`` event, or received the plant's ``finished``: peers leaving
        #: from then on is the run's shutdown, logged at INFO (not a warning for the recording)
        self._run_over = False
        self.log_handler: NodeLogHandler | None = None

    # -- life cycle -------------------------------------------------------------------
    def __enter__(self) -> "NodeTransport":
        self.session = zenoh.open(self._conf)
        try:
            self._forward_logs()
        except BaseException:
            self.session.close()  # no __exit__ after a failed __enter__: an open session would hang the exit
            self.session = None
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop_forwarding_logs()  # before the session closes: its sender publishes on it
        self.stop_heartbeat()
        for m in self._monitors:
            m.close()
        try:
            if self.session is not None:
                self.session.close()
        finally:
            self.session = None

    def _forward_logs(self) -> None:
        """This node's WARNING-and-above records to ``node/<name>/log`` (protocol/nodelog.py)."""
        pub = self.publisher(log_key(self.run, self.node))

        def publish(msg: NodeLog) -> None:
            pub.put(msg.encode())
            self.count("log.forwarded")

        self.log_handler = NodeLogHandler(self.node, self.run, publish, tick=lambda: self.tick, own_only=self.hosted)
        logging.getLogger().addHandler(self.log_handler)

    def _stop_forwarding_logs(self) -> None:
        h, self.log_handler = self.log_handler, None
        if h is None:
            return
        logging.getLogger().removeHandler(h)
        h.close()

    def stop_heartbeat(self) -> None:
        """No heartbeat after this returns (one being sent is waited for)."""
        self._hb_stop.set()
        if self._hb_job is not None:
            self._hb_job.cancel()

    def monitor(self, nodes: set[str], on_change: Callable[[PeerChange], Any] | None = None) -> PeerMonitor:
        """A :class:`PeerMonitor` on ``nodes`` whose changes are also put on :attr:`inbox`."""
        assert self.session is not None

        def changed(ch: PeerChange) -> None:
            if self.hosted:
                previous = speak_as(self.node)
                try:
                    return report(ch)
                finally:
                    speak_as(previous)
            return report(ch)

        def report(ch: PeerChange) -> None:
            self.count(f"peer.{ch.why}")
            # once the run is over (see _run_over), peers ending is its shutdown, not news for the recording
            log.log(
                logging.INFO if self._run_over else logging.WARNING,
                "peer %s is %s (%s)",
                ch.node,
                "up" if ch.up else "down",
                ch.why,
            )
            self.inbox.put(ch)  # type: ignore[arg-type]
            if on_change is not None:
                on_change(ch)

        m = PeerMonitor(self.session, self.run, nodes, changed, bus=self.bus)
        self._monitors.append(m)
        return m

    def stopped(self, k: int = 0) -> None:
        """The node's last message: a ``stopped`` RunEvent with its counters (``RunEvent.counters``).

        The heartbeat is stopped first, so ``sent.*`` in the counters counts every message this
        node published, this one included (what a clean recording must hold).
        """
        self.stop_heartbeat()
        self._run_over = True
        h = self.log_handler
        with self._lock:
            for name in ("dropped", "skipped", "errors") if h is not None else ():
                if getattr(h, name):  # what the log handler could not forward (protocol/nodelog.py)
                    self.counters[f"log.{name}"] = getattr(h, name)
            self.counters["sent.RunEvent"] += 1
            counters = {k_: int(v) for k_, v in sorted(self.counters.items())}
        msg = RunEvent(run=self.run, k=k, node=self.node, event="stopped", detail="", counters=counters)
        self.publisher(key_for(msg)).put(msg.encode())

    def ready(self) -> None:
        """Declare this node's liveliness token (after its subscribers) and start the heartbeat."""
        assert self.session is not None
        self._token = declare_ready(self.session, alive_key(self.run, self.node))
        self.event("ready")
        if self._hb_period > 0:  # on the process's one periodic thread, as this node (protocol/periodic.py)
            self._hb_job = PERIODIC.every(self._hb_period, self._heartbeat, node=self.node if self.hosted else None)

    # -- publish ---------------------------------------------------------------------
    def publisher(self, key: str) -> Any:
        """The publisher of ``key``, declared once.

        Data keeps Zenoh's default congestion control (``DROP`` when a link's queue is full), so
        a frozen subscriber can never block the loop. Run events are the control plane (``ready``,
        ``finished``, ``stopped`` with the node's counters): they block instead of being dropped,
        on their own priority queue (``INTERACTIVE_HIGH``, sent at once: ``express``), which
        data never fills; a node publishes a handful of them per run, so a frozen peer's queue
        of events cannot fill either (docs/reliability.md). Log records (``node/<name>/log``) are
        dropped under congestion too, at the lowest data priority: they never delay data.
        """
        assert self.session is not None
        pub = self._pubs.get(key)
        if pub is None:
            encoding = wire_encoding(message_type_for_key(key))
            if key.endswith(f"/{EVENTS_TOPIC}"):
                pub = self.session.declare_publisher(
                    key,
                    encoding=encoding,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH,
                    express=True,
                )
            elif key.endswith(f"/{LOG_TOPIC}"):
                pub = self.session.declare_publisher(key, encoding=encoding, priority=zenoh.Priority.DATA_LOW)
            else:
                pub = self.session.declare_publisher(key, encoding=encoding)
            self._pubs[key] = pub
        return pub

    def publish(self, msg: Message) -> None:
        """Encode and put ``msg`` on its key (:func:`~rdlmpc.protocol.keys.key_for`), and hand it to the
        co-hosted subscribers of that key (:mod:`~rdlmpc.protocol.localbus`)."""
        cls = type(msg)
        if cls in _KEYED_BY_LINK:  # the messages of every tick: their key and publisher found once per link
            slot = (cls, msg.run, msg.link)  # type: ignore[attr-defined]
            found = self._by_link.get(slot)
            if found is None:
                key = key_for(msg)
                found = self._by_link[slot] = (key, self.publisher(key))
            key, pub = found
        else:
            key = key_for(msg)
            pub = self.publisher(key)
        pub.put(msg.encode())
        if self.bus is not None:
            self.bus.publish(key, msg)
        with self._lock:
            self.counters[_SENT.get(cls) or f"sent.{cls.__name__}"] += 1

    def wait_matching(self, msg_key: str, timeout: float) -> bool:
        """Block until the publisher on ``msg_key`` has a subscriber (first-put-lost trap)."""
        try:
            wait_matching(self.publisher(msg_key), timeout)
            return True
        except TimeoutError:
            return False

    def event(self, event: str, detail: str = "", k: int = 0) -> None:
        """Publish a :class:`RunEvent` (also what the recorder logs as the run's history)."""
        self.publish(RunEvent.trusted(run=self.run, k=k, node=self.node, event=event, detail=detail))

    # -- subscribe --------------------------------------------------------------------
    def subscribe(
        self,
        key_expr: str,
        cls: type[Message] | tuple[type[Message], ...],
        window: Callable[[int], str | None] | None = None,
        dims: Callable[[Message], Mapping[str, int]] | None = None,
    ) -> None:
        """Decode samples on ``key_expr`` as ``cls`` into :attr:`inbox`.

        ``dims(msg)`` gives the sizes the run's system expects of the message's arrays
        (:func:`~rdlmpc.protocol.messages.system_dims`); one of another size is rejected.
        ``window(k)`` may return a reason to reject a well-formed message for tick ``k`` (e.g.
        ``stale_tick``); it runs in the Zenoh thread, so it must only read. Under a flood it is
        also the triage's notion of a wanted tick (:meth:`RateLimits.triage`).
        """
        if self.bus is not None and self.bus.carries(key_expr):
            self._subscribe_local(key_expr, window)
        else:
            self._subscribe_wire(key_expr, cls, window, dims)

    def _subscribe_wire(
        self,
        key_expr: str,
        cls: type[Message] | tuple[type[Message], ...],
        window: Callable[[int], str | None] | None,
        dims: Callable[[Message], Mapping[str, int]] | None,
    ) -> None:
        """``key_expr`` over Zenoh: every sample decoded strictly and checked on receipt (:meth:`subscribe`)."""
        assert self.session is not None
        classes = cls if isinstance(cls, tuple) else (cls,)

        wanted = None if window is None else (lambda k: window(k) is None)

        def on_sample(sample: zenoh.Sample) -> None:
            key, data = str(sample.key_expr), sample.payload.to_bytes()
            if self.limits is not None and self.rate_limited(key, data, wanted):
                return  # over its key's budget and not a wanted new tick: never decoded
            deliver(data, key)

        def handle(data: bytes, key: str) -> None:
            msg = None
            err: ProtocolError | None = None
            for c in classes:
                try:
                    msg = c.decode(data, run=self.run, n_links=self.n_links)
                    break
                except ProtocolError as exc:
                    err = exc
            if msg is None:
                self.reject(reject_bucket(err.field) if err else "payload", str(err), key)
                return
            link = getattr(msg, "link", None)
            if link is not None and link >= 0 and f"/link/{link}/" not in key:
                self.reject("key_link", f"{type(msg).__name__} of link {link} on {key}", key)
                return
            sender = getattr(msg, "node", None)
            if sender is not None and sender != _key_node(key):
                # the key names the sender (and the router's ACL makes it true): the content may not differ
                self.reject("key_node", f"{type(msg).__name__} of node {sender!r} on {key}", key)
                return
            if dims is not None:
                try:
                    msg.check_dims(dims(msg))
                except ProtocolError as exc:
                    self.reject(reject_bucket(exc.field), str(exc), key)
                    return
            reason = window(msg.k) if window is not None else None
            if reason is not None:
                self.reject(reason, f"{type(msg).__name__} k={msg.k}: {reason}", key)
                return
            if isinstance(msg, RunEvent) and msg.node == "plant" and msg.event == "finished":
                self._run_over = True  # here, in the Zenoh thread: before any peer's exit can be reported
            self.inbox.put(msg)

        # the test-only fault injector, when RDLMPC_FAULTS sets one, sits in front of the decoder
        deliver = handle if self.faults is None else self.faults.wrap(self._as_own(handle), self.count)
        self._subs.append(self.session.declare_subscriber(key_expr, direct(self._as_own(on_sample))))

    def _subscribe_local(self, key: str, window: Callable[[int], str | None] | None) -> None:
        """``key``'s messages from the co-hosted agent that publishes it, handed over in process: no decode
        and no receipt check (built by this process's own code), the receiver's window as over Zenoh."""

        reject = self._as_own(self.reject)  # a rejection logs: as this node, in the sender's thread

        def local(msg: Message) -> None:
            reason = window(msg.k) if window is not None else None
            if reason is not None:
                reject(reason, f"{type(msg).__name__} k={msg.k}: {reason}", key)
                return
            self.inbox.put(msg)
            cls = type(msg)
            counter = _IN_PROCESS.get(cls) or f"in_process.{cls.__name__}"
            with self._lock:
                self.counters[counter] += 1

        assert self.bus is not None
        self.bus.subscribe(key, local)  # nothing else in it logs: no mark needed around the whole of it

    def _as_own(self, fn: Callable[..., None]) -> Callable[..., None]:
        """``fn`` with its thread marked as this node's while it runs, when hosted (Zenoh's threads serve
        every session of the process); ``fn`` itself otherwise."""
        if not self.hosted:
            return fn
        node = self.node

        def marked(*args: Any) -> None:
            previous = speak_as(node)
            try:
                fn(*args)
            finally:
                speak_as(previous)

        return marked

    def reject(self, field: str, why: str, key: str = "") -> None:
        """Count and (at most once a second per field) log a rejected message."""
        with self._lock:
            self.counters[f"rejected.{field}"] += 1
            self.counters["rejected"] += 1
            now = time.monotonic()
            if now - self._last_log.get(field, -1e9) < 1.0:
                return
            self._last_log[field] = now
        log.warning("rejected message on %s: %s", key, why)

    def rate_limited(self, key: str, data: bytes, wanted: Callable[[int], bool] | None = None) -> bool:
        """True (counted, logged at most once a second per sender) if the sample is to be refused:
        over its key's budget, and not let through by the triage (:class:`RateLimits`)."""
        assert self.limits is not None
        who = self.limits.over_budget(key, time.monotonic())
        if who is None or (who != "unknown" and self.limits.triage(key, data, wanted)):
            return False
        with self._lock:
            self.counters[f"rate_limited.{who}"] += 1
            self.counters["rate_limited"] += 1
            now = time.monotonic()
            if now - self._last_log.get(f"rate:{who}", -1e9) < 1.0:
                return True
            self._last_log[f"rate:{who}"] = now
        log.warning(
            "refusing messages from %s: over its rate limit (%s so far; on %s)",
            who,
            self.counters[f"rate_limited.{who}"],
            key,
        )
        return True

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    # -- heartbeat --------------------------------------------------------------------
    def _heartbeat(self) -> bool:
        """One heartbeat, with this node's counters, on its session and key; False: no more (stopping)."""
        self._lost_since = self._check_router(self._lost_since)
        with self._lock:
            if self._hb_stop.is_set():
                return False
            self.counters["sent.Heartbeat"] += 1
            stats = dict(self.counters)  # a count that is not an int: the constructor's int() (Message.trusted)
        if self._hb_pub is None:
            self._hb_pub = (heartbeat_key(self.run, self.node), self.publisher(heartbeat_key(self.run, self.node)))
        key, pub = self._hb_pub
        beat = Heartbeat.trusted(
            run=self.run, k=max(0, int(self.tick)), node=self.node, seq=self._hb_seq, wall=time.time(), stats=stats
        )
        try:
            pub.put(beat.encode())
        except Exception as exc:  # a closing session must not kill the node from this thread
            log.debug("heartbeat stopped: %s", exc)
            return False
        if self.bus is not None:
            self.bus.publish(key, beat)  # to co-hosted peers' monitors (PeerMonitor)
        self._hb_seq += 1
        return True

    def _check_router(self, lost_since: float | None) -> float | None:
        """End this node when its session has had no router for :data:`ROUTER_LOST_AFTER` seconds.

        Without the router nothing reaches the node and nothing it sends arrives: a plant would run
        open loop, agents would wait forever. The node sends itself SIGTERM, so one with a shutdown
        handler (the recorder) finishes its file and the others end; the launcher sees the exits.
        """
        try:
            connected = self.session is not None and bool(list(self.session.info.routers_zid()))
        except Exception:  # a closing session
            return lost_since
        now = time.monotonic()
        if connected:
            return None
        if lost_since is None:
            return now
        if now - lost_since >= ROUTER_LOST_AFTER:
            log.error("lost the run's router %.1f s ago: stopping this node", now - lost_since)
            self._hb_stop.set()
            os.kill(os.getpid(), signal.SIGTERM)
        return lost_since
