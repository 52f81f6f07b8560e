"""Which peers are up: a node is *up* while its liveliness token is alive and its application heartbeat
(published every ``heartbeat_period`` by every node) is younger than :data:`HEARTBEAT_TIMEOUT`; so a
frozen process (SIGSTOP), whose Zenoh lease is still alive, is seen as down too."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from .keys import alive_all, heartbeat_key
from .localbus import LocalBus
from .nodelog import speaker
from .periodic import PERIODIC
from .zenohcfg import LivelinessWatcher, direct

#: Seconds after which a node whose heartbeat stopped is treated as down (three periods).
HEARTBEAT_TIMEOUT = 1.5
#: Seconds between a monitor's checks of its peers' heartbeats: a stale one is seen at most this long after
#: :data:`HEARTBEAT_TIMEOUT` (a lost token is seen at once, by its own callback). A sixth of the timeout, on the
#: grid of the heartbeats' period (protocol/periodic.py): a process's periodic thread wakes 4 times a second for
#: its nodes' heartbeats and checks, not 10.
PEER_CHECK_PERIOD = HEARTBEAT_TIMEOUT / 6

log = logging.getLogger("rdlmpc")


class PeerChange:
    """Put on a node's inbox when a watched peer goes down or comes back (wakes the main loop)."""

    def __init__(self, node: str, up: bool, why: str) -> None:
        self.node, self.up, self.why = node, up, why
        self.k = -1

    def __repr__(self) -> str:
        return f"PeerChange({self.node!r}, up={self.up}, {self.why!r})"


class PeerMonitor:
    """Which of ``nodes`` are up: liveliness token alive and heartbeat younger than ``timeout``.

    The appearance of a node's token counts as its first heartbeat (the real first one comes
    ``heartbeat_period`` after the token); a node is down when its token is lost
    (``liveliness_lost``: crash, SIGKILL, network cut, detected by the router at once for a
    closed TCP link) or when its last heartbeat is older than ``timeout`` (``heartbeat_stale``:
    a frozen or wedged process whose Zenoh lease is still alive). ``on_change(PeerChange)`` runs
    on a Zenoh or checker thread. Usable from any session (a node's, or the launcher's router). With ``bus``
    (:mod:`~rdlmpc.protocol.localbus`), the heartbeats of co-hosted peers are handed over in process (their
    sender still puts them on Zenoh, for the others): they stop when the sender does, as over Zenoh, and
    the router does not fan each one out to every session of the host.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        nodes: set[str] | frozenset[str],
        on_change: Callable[[PeerChange], Any] | None = None,
        *,
        timeout: float = HEARTBEAT_TIMEOUT,
        period: float = PEER_CHECK_PERIOD,
        bus: LocalBus | None = None,
    ) -> None:
        self.nodes = set(nodes)
        self.timeout = timeout
        self._on_change = on_change
        self._lock = threading.Lock()
        self._beat: dict[str, float] = {}
        self._up: dict[str, bool] = {}
        self._unseen_beats: set[str] = set()  # heartbeats from nodes whose token was never seen
        self._refreshed: dict[str, float] = {}  # when their token was last asked for
        self.events: list[tuple[float, PeerChange]] = []  #: (monotonic time, change), in order
        self._hb_subs = []
        for n in self.nodes:
            key = heartbeat_key(run, n)
            if bus is not None and bus.carries(key):  # a co-hosted peer's heartbeat, handed over in process
                bus.subscribe(key, self._beat_cb(n))
            else:
                self._hb_subs.append(session.declare_subscriber(key, direct(self._beat_cb(n))))
        self._alive = LivelinessWatcher(session, alive_all(run), on_alive=self._changed, on_lost=self._changed)
        # every `period` on the process's one periodic thread (protocol/periodic.py), as the node that made it
        # (a hosted node's: the checker's own log lines are that node's)
        self._job = PERIODIC.every(period, self._check, node=speaker())

    def _beat_cb(self, node: str) -> Callable[[Any], None]:
        def cb(_beat: Any) -> None:  # a Zenoh sample, or the Heartbeat itself from a co-hosted peer
            with self._lock:
                self._beat[node] = time.monotonic()
                if node not in self._up:
                    self._unseen_beats.add(node)  # the checker asks for its token (not from this Zenoh thread)
            self._evaluate(node)

        return cb

    def _refresh_unseen(self) -> None:
        """A node that beats but whose token this monitor never saw: the subscription missed it
        (never seen counts as not down, so it would never be caught); ask the router for it,
        at most once per ``timeout``."""
        now = time.monotonic()
        with self._lock:
            ask = [
                n for n in self._unseen_beats if n not in self._up and now - self._refreshed.get(n, -1e9) > self.timeout
            ]
            self._unseen_beats.clear()
            for n in ask:
                self._refreshed[n] = now
        for n in ask:
            if n not in self._alive.alive:
                log.info("heartbeats from %s but no token seen: asking the router for it", n)
                self._alive.refresh(n)

    def _changed(self, node: str) -> None:
        if node in self.nodes and hasattr(self, "_alive"):  # history replies may come before __init__ ends
            with self._lock:
                if node in self._alive.alive:
                    # A new incarnation: its token counts as its first sign of life, so a node that
                    # freezes before its first heartbeat is caught too.
                    self._beat[node] = time.monotonic()
            self._evaluate(node)

    def _state(self, node: str) -> tuple[bool, str]:
        if not hasattr(self, "_alive") or node not in self._alive.alive:
            return False, "liveliness_lost"
        with self._lock:
            beat = self._beat.get(node)
        if beat is not None and time.monotonic() - beat > self.timeout:
            return False, "heartbeat_stale"
        return True, "alive"

    def _evaluate(self, node: str) -> None:
        up, why = self._state(node)
        with self._lock:
            was = self._up.get(node)
            if was is None and not up and why == "liveliness_lost":
                return  # never seen: not a loss
            if was == up:
                return
            if was is None:
                # The first sighting counts as a heartbeat, however it came: a token reported while
                # the watcher was still being declared (``_changed`` skips those) would otherwise
                # leave no beat at all, and a node that never beats would never go stale.
                self._beat.setdefault(node, time.monotonic())
            self._up[node] = up
            ch = PeerChange(node, up, why)
            self.events.append((time.monotonic(), ch))
        if was is None and up:
            return  # first sighting: nothing changed for the caller
        if self._on_change is not None:
            self._on_change(ch)

    def _check(self) -> None:
        self._refresh_unseen()
        for n in self.nodes:
            self._evaluate(n)

    def up(self, node: str) -> bool:
        """True while ``node`` is up (see the class docstring); False before its first token."""
        return self._state(node)[0]

    def is_down(self, node: str) -> bool:
        """True once ``node`` was up and is not any more (never seen is not down: it may be starting)."""
        with self._lock:
            seen = node in self._up
        return seen and not self._state(node)[0]

    def close(self) -> None:
        self._job.cancel()
        self._alive.close()
        for sub in self._hb_subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - session already closing
                pass
        self._hb_subs = []

    def __enter__(self) -> "PeerMonitor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
