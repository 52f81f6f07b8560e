"""``rdlmpc join RUN.mcap --agent NAME``: a change of the topology asked of a running launcher, with no secret on disk.

The launcher of a run whose topology may change listens on a unix-domain socket in the run's directory
(``<out>.logs/changes.sock``, :data:`SOCKET_NAME`): the directory is the run's own (mode 0700) and the socket 0600,
so only the run's user can open it (the kernel checks, no password). A client writes one JSON line,
``{"kind": "join", "agent": "v3", "x0": [...]}``; the launcher puts the request on its own key
(:func:`~rdlmpc.protocol.keys.request_key`, the one the plant obeys) through its own session and answers with one
JSON line, the plant's decision: ``{"accepted": true, "k": 42, "reason": "..."}`` (or ``{"error": "..."}``). The
launcher's password never leaves the launcher. With a router of your own (``--connect``) the request may also go
over Zenoh with the launcher's credentials (:mod:`~rdlmpc.launch.replug_request`).
"""

from __future__ import annotations

import json
import os
import socket
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import zenoh

from ..plant.validate import ConfigError
from ..protocol.fields import ProtocolError
from ..protocol.keys import LAUNCHER_SOURCE, plant_key, request_key
from ..protocol.plugplay import KINDS, TopologyDecision, TopologyRequest
from ..protocol.security import LAUNCHER
from .plan import run_dir_of

SOCKET_NAME = "changes.sock"
#: How long the launcher waits for the plant's decision on a request it forwarded [s].
DECISION_TIMEOUT = 60.0
#: The longest request line a client may send [bytes].
MAX_LINE = 4096


def socket_path(out: Path) -> Path:
    """Where the launcher of the run recording to ``out`` listens for changes."""
    return run_dir_of(Path(out)) / SOCKET_NAME


class ChangeSocket:
    """The launcher's side (module docstring): a thread that takes one request per connection."""

    def __init__(self, path: Path, session: zenoh.Session, run: str) -> None:
        self.path, self.session, self.run = Path(path), session, run
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)  # created 0600: no moment in which another user could connect
        try:
            self.path.unlink(missing_ok=True)
            self.sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        self.sock.listen(4)
        self.pub = session.declare_publisher(request_key(run, LAUNCHER))
        self._lock = threading.Lock()  # one request at a time: the plant takes one change at a time
        self._thread = threading.Thread(target=self._serve, name="changes", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return  # closed
            with conn:
                try:
                    answer = self._answer(conn.makefile("rb").readline(MAX_LINE))
                except Exception as exc:  # one bad client must not stop the service
                    answer = {"error": f"{type(exc).__name__}: {exc}"}
                try:
                    conn.sendall((json.dumps(answer) + "\n").encode())
                except OSError:
                    pass

    def _answer(self, line: bytes) -> dict:
        try:
            req = json.loads(line)
        except ValueError:
            return {"error": 'expected one JSON line {"kind", "agent", "x0"}'}
        if not isinstance(req, dict) or req.get("kind") not in KINDS or not isinstance(req.get("agent"), str):
            return {"error": f"expected kind one of {list(KINDS)} and an agent's name"}
        x0 = req.get("x0") or []
        if not isinstance(x0, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x0):
            return {"error": "x0: expected a list of numbers"}
        with self._lock:
            d = _ask(self.session, self.pub, self.run, req["kind"], req["agent"], x0, DECISION_TIMEOUT)
        if d is None:
            return {"error": f"no decision on {req['kind']} of {req['agent']!r} within {DECISION_TIMEOUT:g} s"}
        return {"accepted": d.accepted, "k": d.k, "reason": d.reason}

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        self.path.unlink(missing_ok=True)
        self.pub.undeclare()


def _ask(
    session: zenoh.Session, pub, run: str, kind: str, agent: str, x0: Sequence[float], timeout: float
) -> TopologyDecision | None:
    """Put the launcher's request through ``pub`` and wait for the plant's decision on it (None: none in time)."""
    got: list[TopologyDecision] = []
    done = threading.Event()

    def on_decision(sample: zenoh.Sample) -> None:
        try:
            d = TopologyDecision.decode(sample.payload.to_bytes(), run=run)
        except ProtocolError:
            return
        if (d.kind, d.agent) == (kind, agent) and not done.is_set():
            got.append(d)
            done.set()

    sub = session.declare_subscriber(plant_key(run, TopologyDecision.TOPIC), on_decision)
    try:
        pub.put(
            TopologyRequest(
                run=run, k=0, kind=kind, agent=agent, x0=np.asarray(x0, dtype=float), source=LAUNCHER_SOURCE
            ).encode()
        )
        done.wait(timeout)
    finally:
        sub.undeclare()
    return got[0] if got else None


def ask_launcher(
    out: Path | str, kind: str, agent: str, x0: Sequence[float] | None = None, timeout: float = DECISION_TIMEOUT + 5.0
) -> dict:
    """The client (``rdlmpc join RUN.mcap``): the launcher's answer, ``{"accepted", "k", "reason"}``. Raises
    ConfigError (one line) when no launcher of that run listens, or it answers an error."""
    path = socket_path(Path(out))
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        s.connect(str(path))
    except OSError as exc:
        s.close()
        raise ConfigError(
            f"{out}: no launcher of a running run listens at {path} ({exc.strerror or exc}; is the "
            "run going, does its config allow changes?)"
        ) from None
    with s:
        s.sendall((json.dumps({"kind": kind, "agent": agent, "x0": list(x0 or [])}) + "\n").encode())
        line = s.makefile("rb").readline(MAX_LINE)
    try:
        answer = json.loads(line)
    except ValueError:
        raise ConfigError(f"{out}: the launcher closed the connection without an answer (did the run end?)") from None
    if "error" in answer:
        raise ConfigError(f"{out}: {answer['error']}")
    return answer


__all__ = ["DECISION_TIMEOUT", "SOCKET_NAME", "ChangeSocket", "ask_launcher", "socket_path"]
