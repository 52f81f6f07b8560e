"""What every node process shares: a Zenoh session, typed publish/subscribe, counters, heartbeat.

A node opens one :class:`NodeTransport` (a context manager, so the session is always
closed: a Zenoh session with callbacks hangs the interpreter at exit otherwise). Incoming
samples are decoded strictly in the Zenoh callback with the one message definition of
:mod:`rdlmpc.protocol.messages`; a bad one is counted under ``rejected.<field>``, logged
(rate-limited) and dropped, so it never reaches the estimator or the controller and never
raises in the node. Good ones land in :attr:`NodeTransport.inbox`, which the node's main
loop drains: all control logic runs in one thread.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from ..protocol.keys import alive_key, heartbeat_key, key_for
from ..protocol.messages import Heartbeat, Message, ProtocolError, RunEvent
from .zenohcfg import client_config, declare_ready, wait_matching

log = logging.getLogger("rdlmpc")


def setup_logging(node: str, level: int = logging.INFO) -> None:
    """One line per record on stderr, prefixed with the node name (the supervisor keeps it)."""
    logging.basicConfig(level=level, format=f"%(asctime)s {node} %(levelname)s %(message)s", force=True)


class NodeTransport:
    """A node's Zenoh session and its typed endpoints.

    Parameters
    ----------
    node : str
        Node name (``plant``, ``agent-3``, ``central``, ``recorder``).
    run : str
        Run id; every key lives under ``rdlmpc/<run>/@v1``.
    connect : list of str
        Router endpoints.
    n_links : int
        Chain size, for validating link indices and array sizes.
    zenoh_config : str, optional
        A Zenoh JSON5 config file to start from (TLS, access control).
    heartbeat_period : float
        Seconds between heartbeats (0: none).
    """

    def __init__(self, node: str, run: str, connect: list[str], n_links: int, *,
                 zenoh_config: str | None = None, heartbeat_period: float = 0.5) -> None:
        self.node, self.run, self.n_links = node, run, n_links
        self._conf = client_config(connect, zenoh_config_file=zenoh_config)
        self.inbox: queue.Queue[Message] = queue.Queue()
        self.counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._token: Any = None
        self._hb_period = heartbeat_period
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._last_log: dict[str, float] = {}
        self.session: zenoh.Session | None = None

    # -- life cycle -------------------------------------------------------------------
    def __enter__(self) -> "NodeTransport":
        self.session = zenoh.open(self._conf)
        return self

    def __exit__(self, *exc: object) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
        try:
            if self.session is not None:
                self.session.close()
        finally:
            self.session = None

    def ready(self) -> None:
        """Declare this node's liveliness token (after its subscribers) and start the heartbeat."""
        assert self.session is not None
        self._token = declare_ready(self.session, alive_key(self.run, self.node))
        self.event("ready")
        if self._hb_period > 0:
            self._hb_thread = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
            self._hb_thread.start()

    # -- publish ---------------------------------------------------------------------
    def publisher(self, key: str) -> Any:
        assert self.session is not None
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
        return pub

    def publish(self, msg: Message) -> None:
        """Encode and put ``msg`` on its key (:func:`~rdlmpc.protocol.keys.key_for`)."""
        self.publisher(key_for(msg)).put(msg.encode())
        with self._lock:
            self.counters[f"sent.{type(msg).__name__}"] += 1

    def wait_matching(self, msg_key: str, timeout: float) -> bool:
        """Block until the publisher on ``msg_key`` has a subscriber (first-put-lost trap)."""
        try:
            wait_matching(self.publisher(msg_key), timeout)
            return True
        except TimeoutError:
            return False

    def event(self, event: str, detail: str = "", k: int = 0) -> None:
        """Publish a :class:`RunEvent` (also what the recorder logs as the run's history)."""
        self.publish(RunEvent(run=self.run, k=k, node=self.node, event=event, detail=detail))

    # -- subscribe --------------------------------------------------------------------
    def subscribe(self, key_expr: str, cls: type[Message] | tuple[type[Message], ...],
                  accept: Callable[[Message], str | None] | None = None) -> None:
        """Decode samples on ``key_expr`` as ``cls`` into :attr:`inbox`.

        ``accept(msg)`` may return a reason to reject a well-formed message (e.g. a stale tick);
        it runs in the Zenoh thread, so it must only read.
        """
        assert self.session is not None
        classes = cls if isinstance(cls, tuple) else (cls,)

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            msg = None
            err: ProtocolError | None = None
            for c in classes:
                try:
                    msg = c.decode(data, run=self.run, n_links=self.n_links)
                    break
                except ProtocolError as exc:
                    err = exc
            if msg is None:
                self.reject(err.field if err else "payload", str(err), str(sample.key_expr))
                return
            reason = accept(msg) if accept is not None else None
            if reason is not None:
                self.reject(reason, f"{type(msg).__name__} k={msg.k}: {reason}", str(sample.key_expr))
                return
            self.inbox.put(msg)

        self._subs.append(self.session.declare_subscriber(key_expr, on_sample))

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

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    # -- heartbeat --------------------------------------------------------------------
    def _heartbeat(self) -> None:
        seq = 0
        key = heartbeat_key(self.run, self.node)
        while not self._hb_stop.wait(self._hb_period):
            with self._lock:
                stats = {k: int(v) for k, v in self.counters.items()}
            try:
                self.publisher(key).put(Heartbeat(run=self.run, k=0, node=self.node, seq=seq, wall=time.time(),
                                                  stats=stats).encode())
            except Exception as exc:  # a closing session must not kill the node from this thread
                log.debug("heartbeat stopped: %s", exc)
                return
            seq += 1
