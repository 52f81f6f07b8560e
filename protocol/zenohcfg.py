"""Zenoh configuration and small session helpers shared by the launcher and every node.

Topology
--------
One *router* runs inside the launcher (:class:`EmbeddedRouter`, listening on
``tcp/127.0.0.1:<port>``) and every node process opens a *client* session to it
(:func:`client_config`). Client mode is chosen over peer mode because

* a client never listens (no open port per agent; peer mode listens on ``tcp/[::]:0``
  by default), so all traffic stays on the loopback link to the router;
* there is no peer mesh to form and no gossip, so N nodes give N TCP links, all
  through one router, and start-up is deterministic;
* a router per run is the natural isolation boundary: two runs on two routers never
  see each other (multicast and gossip scouting are off everywhere).

Every config built here sets ``scouting/multicast/enabled = false``,
``scouting/gossip/enabled = false`` and ``scouting/delay = 0``. With multicast off, a
client session opens at once; a peer session with the default delay sometimes waits out
the scouting delay.

Readiness barriers
------------------
* :func:`declare_ready` / :func:`wait_for_liveliness` / :class:`LivelinessWatcher`:
  a node declares a liveliness token once its subscribers (and matched publishers) are
  in place; the launcher waits for the set of expected tokens instead of sleeping.
* :func:`wait_matching`: a ``put`` right after ``declare_publisher`` is dropped when
  the session does not yet know a matching subscriber (write-side filtering); block
  until the publisher matches before the first put that must not be lost. Note that
  ``Publisher.matching_status`` is a :class:`zenoh.MatchingStatus` object (always
  truthy); read its ``.matching`` attribute.

Traps (zenoh-python 1.10)
-------------------------
* A process whose session has callback subscribers hangs at interpreter exit unless
  the session is closed: use ``with zenoh.open(conf) as session:``.
* ``fork()`` while a session is open hangs the child (multiprocessing "fork" start
  method): never use it. ``subprocess.Popen`` *is* safe while a session (even the
  router) is open, because CPython's ``_posixsubprocess`` does fork+exec in C without
  running Python code or touching Zenoh's threads in between; but do not pass
  ``preexec_fn`` (it runs Python in the forked child). See
  :mod:`rdlmpc.launch.supervisor`.
* Zenoh handler ``recv()`` blocks in Rust and delays Python signal handlers; loops
  that must react to Ctrl-C should use callbacks + :class:`threading.Event` waits with
  a timeout, or ``try_recv`` polling.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import zenoh

__all__ = [
    "EmbeddedRouter",
    "LivelinessWatcher",
    "client_config",
    "declare_ready",
    "host_router_config",
    "users_beside",
    "free_port",
    "key_suffix",
    "router_config",
    "wait_for_liveliness",
    "wait_matching",
]

#: Default time a client keeps retrying to reach its router before ``zenoh.open`` fails.
DEFAULT_CONNECT_TIMEOUT = 5.0


def _set(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


#: Zenoh's environment variable for a config file (zenohd and the Zenoh tools read it too); an
#: explicit ``--zenoh-config`` wins over it. rdlmpc still sets mode, endpoints and scouting.
ZENOH_CONFIG_ENV = "ZENOH_CONFIG"


def _base(zenoh_config_file: str | Path | None) -> zenoh.Config:
    if zenoh_config_file is None:
        zenoh_config_file = os.environ.get(ZENOH_CONFIG_ENV) or None
    if zenoh_config_file is None:
        return zenoh.Config()
    return zenoh.Config.from_file(str(zenoh_config_file))


#: Scouting off in every config: no multicast, no gossip, no delay (the endpoints are explicit).
NO_SCOUTING: dict[str, Any] = {
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": False,
    "scouting/delay": 0,
}


def _config(
    zenoh_config_file: str | Path | None, extra: Mapping[str, Any] | None, ours: Mapping[str, Any]
) -> zenoh.Config:
    """The base config (file or default), then ``extra``, then ``ours`` and :data:`NO_SCOUTING`,
    which win over both."""
    conf = _base(zenoh_config_file)
    for settings in (extra or {}, ours, NO_SCOUTING):  # in this order: a later key wins
        for key, value in settings.items():
            _set(conf, key, value)
    return conf


def client_config(
    connect: list[str],
    *,
    zenoh_config_file: str | Path | None = None,
    mode: Literal["client", "peer"] = "client",
    connect_timeout: float | None = DEFAULT_CONNECT_TIMEOUT,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Config for a node session that reaches the run's router at ``connect``.

    Parameters
    ----------
    connect : list of str
        Router endpoints, e.g. ``["tcp/127.0.0.1:7447"]`` (``tls/...`` with a TLS file).
    zenoh_config_file : path, optional
        A user Zenoh JSON5 config to start from (TLS, access control, ...). Only
        ``mode``, ``connect/endpoints``, ``listen/endpoints`` (emptied), scouting
        (multicast, gossip off, delay 0) and, if given, ``connect/timeout_ms`` are
        overridden.
    mode : "client" or "peer"
        ``client`` (default, see module docstring). ``peer`` is kept for experiments;
        it is configured not to listen, so it too talks only to the router.
    connect_timeout : float or None
        Seconds ``zenoh.open`` keeps retrying before raising ``zenoh.ZError``
        (``None``: leave Zenoh's default, which fails at once if the router is absent).
    extra : mapping, optional
        More keys to set (path -> value), e.g. a node's credentials
        (:meth:`rdlmpc.protocol.security.RunSecurity.client_extra`).
    """
    if not connect:
        raise ValueError("client_config needs at least one router endpoint")
    ours: dict[str, Any] = {"mode": mode, "connect/endpoints": list(connect), "listen/endpoints": []}
    if connect_timeout is not None:
        ours["connect/timeout_ms"] = max(0, int(connect_timeout * 1000))
    return _config(zenoh_config_file, extra, ours)


def router_config(
    listen: list[str],
    *,
    zenoh_config_file: str | Path | None = None,
    connect: list[str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Config for the run's router listening on ``listen`` (e.g. ``tcp/127.0.0.1:7447``).

    ``connect`` (default none) lets a router join another router explicitly; with
    scouting off, routers never find each other on their own. ``extra`` sets more keys
    (path -> value), e.g. the run's authentication and access control
    (:meth:`rdlmpc.protocol.security.RunSecurity.router_extra`).
    """
    if not listen:
        raise ValueError("router_config needs at least one listen endpoint")
    return _config(
        zenoh_config_file,
        extra,
        {"mode": "router", "listen/endpoints": list(listen), "connect/endpoints": list(connect or [])},
    )


#: The scheme of a host router's one listening endpoint: a Unix socket, reachable from its own machine only
#: (and, in its daemon's private folder, by its own user only).
HOST_ROUTER_SCHEME = "unixsock-stream"
#: The longest path of a Unix socket (``sun_path`` is 108 bytes with its terminating NUL).
UNIX_PATH_MAX = 107


def users_beside(zenoh_config_file: str | Path | None) -> dict[str, Any]:
    """The key that takes a relative ``dictionary_file`` of ``zenoh_config_file`` beside that file, not in the
    current directory (Zenoh's reading), so that the file and its users' file can be moved together; ``{}`` for
    an absolute one or none."""
    if zenoh_config_file is None:
        return {}
    users = json.loads(zenoh.Config.from_file(str(zenoh_config_file)).get_json("transport/auth/usrpwd/dictionary_file"))
    if not users or Path(users).is_absolute():
        return {}
    return {"transport/auth/usrpwd/dictionary_file": str(Path(zenoh_config_file).resolve().parent / users)}


def host_router_config(socket_path: str | Path, connect: str, zenoh_config_file: str | Path) -> zenoh.Config:
    """Config for a host's own router (``rdlmpc run --router-per-host``): it listens on the Unix socket
    ``socket_path`` only (its machine's nodes) and connects out to the run's main router at ``connect``, with
    ``zenoh_config_file`` (``rdlmpc deploy``'s ``router-<host>.json5``: its login there, its clients' users
    (:func:`users_beside`) and its access-control list)."""
    if len(str(socket_path)) > UNIX_PATH_MAX:
        raise ValueError(f"the Unix socket path {socket_path} is longer than {UNIX_PATH_MAX} bytes")
    return router_config(
        [f"{HOST_ROUTER_SCHEME}/{socket_path}"],
        zenoh_config_file=zenoh_config_file,
        connect=[connect],
        extra=users_beside(zenoh_config_file),
    )


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (racy by nature; retry on bind error)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class EmbeddedRouter:
    """A Zenoh router session opened in this process, for one run.

    >>> with EmbeddedRouter() as router:           # doctest: +SKIP
    ...     conf = client_config([router.endpoint])

    ``port=None`` picks a free port on 127.0.0.1 (retrying a few times if another
    process grabs it first). ``.session`` is the router's own session: the launcher may
    use it directly to publish, subscribe and watch liveliness.
    """

    def __init__(
        self,
        port: int | None = None,
        *,
        host: str = "127.0.0.1",
        zenoh_config_file: str | Path | None = None,
        attempts: int = 5,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        self._extra = dict(extra or {})
        self._port = port
        self._host = host
        self._file = zenoh_config_file
        self._attempts = max(1, attempts if port is None else 1)
        self.endpoint: str = ""
        self.port: int = 0
        self._session: zenoh.Session | None = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("EmbeddedRouter is not open")
        return self._session

    def open(self) -> EmbeddedRouter:
        if self._session is not None:
            return self
        last: Exception | None = None
        for _ in range(self._attempts):
            port = self._port if self._port is not None else free_port(self._host)
            endpoint = f"tcp/{self._host}:{port}"
            try:
                self._session = zenoh.open(router_config([endpoint], zenoh_config_file=self._file, extra=self._extra))
            except zenoh.ZError as exc:  # port taken between free_port() and bind
                last = exc
                continue
            self.port, self.endpoint = port, endpoint
            return self
        raise RuntimeError(f"could not open a Zenoh router on {self._host}: {last}")

    def close(self) -> None:
        session, self._session = self._session, None
        if session is not None and not session.is_closed():
            session.close()

    def __enter__(self) -> EmbeddedRouter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self._session is not None else "closed"
        return f"EmbeddedRouter({self.endpoint or '-'}, {state})"


# ---------------------------------------------------------------------------
# Liveliness
# ---------------------------------------------------------------------------


def _is_wild(chunk: str) -> bool:
    return "*" in chunk or "$" in chunk


def key_suffix(key_expr: str, key: str) -> str:
    """The part of ``key`` matched by the wildcard part of ``key_expr``.

    ``key_suffix("@rdlmpc_lv/r1/*", "@rdlmpc_lv/r1/agent0") == "agent0"``;
    with ``.../**`` a multi-chunk suffix such as ``"agent/0"`` is returned.
    """
    prefix: list[str] = []
    for chunk in key_expr.split("/"):
        if _is_wild(chunk):
            break
        prefix.append(chunk)
    parts = key.split("/")
    return "/".join(parts[len(prefix) :]) if prefix == parts[: len(prefix)] else key


#: Set to ``1`` (benchmarks only: ``benchmarks/runtime.py --callbacks thread``) to run the nodes' callbacks on
#: zenoh-python's own Python thread instead, for measuring one against the other in the same hour.
CALLBACK_THREAD_ENV = "RDLMPC_CALLBACK_THREAD"
#: Set to ``0`` (benchmarks only: ``benchmarks/runtime.py --callbacks unpinned``) to let each direct callback
#: create and delete its Python thread state, as zenoh-python does by itself (see :func:`direct`).
CALLBACK_KEEP_STATE_ENV = "RDLMPC_CALLBACK_KEEP_STATE"

#: Zenoh threads (by native id) that hold a Python thread state of their own for the process's lifetime.
_KEPT_STATE: set[int] = set()


def _keep_thread_state(callback: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``callback``, which on its first call on a thread takes one ``PyGILState_Ensure`` it never releases.

    zenoh-python enters Python from its Rust threads through ``PyGILState_Ensure``/``Release``; a thread
    that has no Python thread state gets a new one on every callback and loses it at the end, a good part
    of a direct callback's fixed cost (docs/performance.md, "The floor of Python and Zenoh"). With one
    unmatched ``Ensure`` the count never falls to zero, so the state is created once per thread and kept:
    later callbacks only take and release the GIL. The threads are Zenoh's runtime threads, a handful per
    process; their states live until the process ends. Sessions are closed before the interpreter ends
    (the house rule, and a session with callbacks hangs at exit otherwise), so no callback runs on a kept
    state after finalisation has freed it.
    """
    import ctypes  # here: only the nodes' callbacks need it

    ensure = ctypes.pythonapi.PyGILState_Ensure  # the GIL is held here (PyDLL): a nested Ensure, counted
    kept = _KEPT_STATE

    def on_sample(sample: Any) -> Any:
        if threading.get_native_id() not in kept:
            kept.add(threading.get_native_id())
            ensure()
        return callback(sample)

    return on_sample


def direct(callback: Callable[[Any], Any]) -> Any:
    """``callback`` run on the Zenoh thread that received the sample (not on a Python thread of its own).

    zenoh-python's default (``indirect=True``) hands every sample to a dedicated Python thread:
    one more wake-up and GIL hand-over per message. Every callback here only decodes, checks and
    queues, so it runs where the sample arrives, on a thread that keeps its Python thread state
    between callbacks (:func:`_keep_thread_state`; both savings are measured in docs/performance.md).
    """
    if os.environ.get(CALLBACK_THREAD_ENV) == "1":
        return zenoh.handlers.Callback(callback, indirect=True)
    if os.environ.get(CALLBACK_KEEP_STATE_ENV) != "0":
        callback = _keep_thread_state(callback)
    return zenoh.handlers.Callback(callback, indirect=False)


def declare_ready(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``key``; keep the returned token alive (it is
    undeclared when dropped, undeclared explicitly, or when the session closes)."""
    return session.liveliness().declare_token(key)


#: Seconds a :meth:`LivelinessWatcher.refresh` query waits for the router's replies.
REFRESH_TIMEOUT_S = 2.0


class LivelinessWatcher:
    """Thread-safe view of the liveliness tokens alive under ``key_expr``.

    ``on_alive(suffix)`` / ``on_lost(suffix)`` run on a Zenoh thread, outside the
    internal lock; keep them short (set a flag, put on a queue). With
    ``history=True`` (default) tokens already alive are reported at declaration.
    Usable as a context manager; :meth:`close` undeclares the subscriber.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        *,
        on_alive: Callable[[str], Any] | None = None,
        on_lost: Callable[[str], Any] | None = None,
        history: bool = True,
    ) -> None:
        self.key_expr = key_expr
        self._session = session
        self._on_alive = on_alive
        self._on_lost = on_lost
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._lost: list[str] = []
        self._sub = session.liveliness().declare_subscriber(key_expr, direct(self._callback), history=history)

    def _callback(self, sample: zenoh.Sample) -> None:
        suffix = key_suffix(self.key_expr, str(sample.key_expr))
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                changed = suffix not in self._alive
                self._alive.add(suffix)
            else:
                changed = suffix in self._alive
                self._alive.discard(suffix)
                if changed:
                    self._lost.append(suffix)
            self._cond.notify_all()
        cb = self._on_alive if alive else self._on_lost
        if changed and cb is not None:
            cb(suffix)

    def refresh(self, suffix: str) -> None:
        """Ask the router again whether ``suffix``'s token is alive; a reply counts as its appearance.

        For a token the subscription missed (its history and its live declaration can cross at the
        router); non-blocking, the replies come on a Zenoh thread.
        """
        prefix = self.key_expr.rsplit("/", 1)[0]

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                self._callback(reply.ok)

        self._session.liveliness().get(f"{prefix}/{suffix}", direct(on_reply), timeout=REFRESH_TIMEOUT_S)

    @property
    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    @property
    def lost(self) -> tuple[str, ...]:
        """Every suffix whose token disappeared, in order (a node may appear twice)."""
        with self._cond:
            return tuple(self._lost)

    def wait_for(self, expected: Iterable[str], timeout: float) -> set[str]:
        """Block until every suffix in ``expected`` is alive; return the alive set.

        Raises :class:`TimeoutError` naming the missing suffixes.
        """
        want = set(expected)
        deadline = time.monotonic() + timeout
        with self._cond:
            while not want <= self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(want - self._alive)
                    raise TimeoutError(
                        f"liveliness on {self.key_expr!r}: missing {missing} after "
                        f"{timeout:g}s (alive: {sorted(self._alive)})"
                    )
                self._cond.wait(left)
            return set(self._alive)

    def wait_lost(self, name: str, timeout: float) -> None:
        """Block until ``name`` is not alive (raises :class:`TimeoutError`)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while name in self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{name!r} still alive on {self.key_expr!r}")
                self._cond.wait(left)

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.undeclare()

    def __enter__(self) -> LivelinessWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_liveliness(session: zenoh.Session, key_expr: str, expected: Iterable[str], timeout: float) -> set[str]:
    """Readiness barrier: return once every ``expected`` token suffix under
    ``key_expr`` (e.g. ``@rdlmpc_lv/<run>/*``) is alive.

    Returns the alive suffixes (a superset of ``expected``). Raises
    :class:`TimeoutError` whose message names the missing ones.
    """
    with LivelinessWatcher(session, key_expr, history=True) as watcher:
        return watcher.wait_for(expected, timeout)


# ---------------------------------------------------------------------------
# Publisher matching
# ---------------------------------------------------------------------------


def _matching(status: Any) -> bool:
    # zenoh 1.x: Publisher.matching_status is a MatchingStatus (always truthy).
    return bool(getattr(status, "matching", status))


def wait_matching(publisher: zenoh.Publisher, timeout: float) -> None:
    """Block until ``publisher`` has at least one matching subscriber.

    Raises :class:`TimeoutError` (naming the key) if none appears within ``timeout``.
    """
    matched = threading.Event()

    def _on_status(status: zenoh.MatchingStatus) -> None:
        if _matching(status):
            matched.set()

    listener = publisher.declare_matching_listener(_on_status)
    try:
        # Checked after the listener exists, so a match in between is not missed.
        if _matching(publisher.matching_status):
            return
        if not matched.wait(timeout):
            raise TimeoutError(f"no subscriber matched {str(publisher.key_expr)!r} within {timeout:g}s")
    finally:
        listener.undeclare()
