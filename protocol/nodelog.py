"""A node's own log records over the run's middleware, so that the recording holds them.

:class:`NodeLogHandler` is a :class:`logging.Handler` for a node's WARNING-and-above records.
Each record becomes a :class:`~rdlmpc.protocol.messages.NodeLog` published on the node's own
key ``node/<name>/log`` (:func:`~rdlmpc.protocol.keys.log_key`), which the recorder writes to
the MCAP file like any message and, as a ``foxglove.Log``, on ``/log`` beside the run events
(:mod:`~rdlmpc.protocol.mcaplog`). :class:`~rdlmpc.protocol.transport.NodeTransport` installs
one on the root logger once its session is open and removes it before the session closes.

What a log handler in a control loop must never do, and how this one avoids it:

* **block the node**: :meth:`emit` only puts the message on a bounded queue (never waiting);
  a sender thread publishes it. A full queue drops the record and counts it.
* **recurse**: a record logged *while* this handler forwards one (the publish path, or a
  record's own arguments that log when formatted) is not forwarded: records of the sender
  thread are skipped, and so is a record emitted while the same thread is inside :meth:`emit`.
  They still reach the node's other handlers (its stderr log).
* **raise**: every failure (a message that does not validate, a publish that fails on a
  closing session) is counted, never raised into the logging call.
* **flood**: a token bucket caps the records forwarded (:data:`~rdlmpc.protocol.ratelimit.LOG_RATE`
  a second, bursts of :data:`~rdlmpc.protocol.ratelimit.LOG_BURST`, half of what the receivers'
  rate limits allow the key). Records over the cap are counted; the next time the bucket has a
  token, one summary record (``dropped`` = how many, level WARNING) says so before the next real
  one, and :meth:`close` sends the last such summary.

No zenoh here: the handler is given a ``publish(NodeLog)`` callable (tests give it a list's append).

**Several nodes in one process** (``rdlmpc run --agents-per-process K``): every node's handler sits on
the same root logger, so each record must go to its own node's handler only. The code that runs for
a node marks its thread with :func:`speak_as` (an agent's loop thread for its life; a transport's
callbacks around each call); a handler made with ``own_only=True`` forwards the records of threads
marked as its node and of unmarked threads (the host's own few records), and ignores the others.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from .messages import NodeLog
from .ratelimit import LOG_BURST, LOG_RATE, TokenBucket

__all__ = ["NodeLogHandler", "MAX_TEXT", "QUEUE_SIZE", "CLOSE_TIMEOUT", "SUMMARY_LOGGER", "speak_as", "speaker"]

#: Characters of a record's message forwarded at most (a record dumping a huge object stays one
#: small message; the node's stderr log keeps the whole text).
MAX_TEXT = 2000
#: Records waiting for the sender thread at most; the token bucket keeps it far from full unless
#: publishing stalls.
QUEUE_SIZE = 4 * int(LOG_BURST)
#: Seconds :meth:`NodeLogHandler.close` waits for the sender thread to publish what is queued.
CLOSE_TIMEOUT = 1.0
#: The logger name of the handler's own summary records (``dropped`` > 0).
SUMMARY_LOGGER = "rdlmpc.nodelog"

_STOP = object()
_SPEAKER = threading.local()


def speaker() -> str | None:
    """The node this thread is marked as speaking for (:func:`speak_as`), or None."""
    return getattr(_SPEAKER, "node", None)


def speak_as(node: str | None) -> str | None:
    """Mark this thread's records as ``node``'s (None: unmarked); returns the previous mark, to restore.
    A plain function, not a context manager: it runs around every received sample of a hosted node."""
    previous = getattr(_SPEAKER, "node", None)
    _SPEAKER.node = node
    return previous


class NodeLogHandler(logging.Handler):
    """Forward WARNING-and-above records of node ``node`` of run ``run`` as :class:`NodeLog` messages.

    Parameters
    ----------
    node, run : str
        Who logs, in which run (the message's ``node`` and ``run``).
    publish : callable
        ``publish(msg)``: sends one :class:`NodeLog` (called on the handler's sender thread only).
    tick : callable, optional
        The node's current tick (the message's ``k``; in lockstep the recording's time).
    rate, burst : float
        The cap: records a second and burst (module notes).
    clock : callable
        Monotonic seconds, for the cap (tests pass their own).
    own_only : bool
        Forward only the records of threads marked as ``node`` or unmarked (:func:`speak_as`): for a
        process that hosts several nodes, each with its handler on the same logger.

    Attributes
    ----------
    forwarded, dropped, skipped, errors : int
        Records queued for publishing; refused over the cap or a full queue; not forwarded
        because logged from inside the forwarding path; lost to a failure (bad message, publish).
    """

    def __init__(
        self,
        node: str,
        run: str,
        publish: Callable[[NodeLog], object],
        *,
        tick: Callable[[], int] = lambda: 0,
        rate: float = LOG_RATE,
        burst: float = LOG_BURST,
        clock: Callable[[], float] = time.monotonic,
        level: int = logging.WARNING,
        own_only: bool = False,
    ) -> None:
        super().__init__(level)
        self.node, self.run = node, run
        self.own_only = own_only
        self._publish, self._tick, self._clock = publish, tick, clock
        self._bucket = TokenBucket.full(rate, burst, clock())
        self._queue: queue.Queue[object] = queue.Queue(QUEUE_SIZE)
        self._local = threading.local()
        self._pending_drops = 0  # dropped since the last summary
        self._closed = False
        self.forwarded = self.dropped = self.skipped = 0
        self._emit_errors = self._send_errors = 0  # one counter per thread that writes it
        self._thread = threading.Thread(target=self._send_all, name="nodelog", daemon=True)
        self._thread.start()

    # -- the logging call's side: never blocks, never raises -------------------------------
    def emit(self, record: logging.LogRecord) -> None:
        # logging.Handler.handle holds self.lock (an RLock) around emit: one thread at a time here,
        # and a record logged from inside emit on the same thread re-enters: the flag stops it.
        if self.own_only and speaker() not in (None, self.node):
            return  # another hosted node's record: its own handler forwards it
        if self._closed or threading.current_thread() is self._thread or getattr(self._local, "busy", False):
            self.skipped += 1
            return
        self._local.busy = True
        try:
            self._admit(record)
        except Exception:  # noqa: BLE001 - a log call must never raise
            self._emit_errors += 1
        finally:
            self._local.busy = False

    def _admit(self, record: logging.LogRecord) -> None:
        now = self._clock()
        if not self._bucket.take(now):
            self._drop()
            return
        if self._pending_drops:
            # the summary takes this token; the record needs one more, or it is the next summary's
            if not self._put(self._summary()):
                self._drop()  # no room for either: the queue is full
                return
            self._pending_drops = 0
            if not self._bucket.take(now):
                self._drop()
                return
        if not self._put(self._message(record)):
            self._drop()

    @property
    def errors(self) -> int:
        return self._emit_errors + self._send_errors

    def _drop(self) -> None:
        self.dropped += 1
        self._pending_drops += 1

    def _put(self, msg: NodeLog) -> bool:
        try:
            self._queue.put_nowait(msg)
        except queue.Full:
            return False
        self.forwarded += 1
        return True

    def _summary(self) -> NodeLog:
        n = self._pending_drops
        return NodeLog(
            run=self.run,
            k=self._k(),
            node=self.node,
            level=logging.WARNING,
            logger=SUMMARY_LOGGER,
            text=f"{n} log record{'s' if n != 1 else ''} not forwarded: over this node's cap of "
            f"{self._bucket.rate:g} a second (its stderr log has them)",
            file="",
            line=0,
            wall=time.time(),
            dropped=n,
        )

    def _message(self, record: logging.LogRecord) -> NodeLog:
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001 - bad format arguments: the template is still worth sending
            text = str(record.msg)
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            text = f"{text} ({type(exc).__name__}: {exc})"
        if len(text) > MAX_TEXT:
            text = text[: MAX_TEXT - 1] + "…"
        return NodeLog(
            run=self.run,
            k=self._k(),
            node=self.node,
            level=max(0, int(record.levelno)),
            logger=str(record.name),
            text=text,
            file=str(record.pathname or ""),
            line=max(0, int(record.lineno or 0)),
            wall=float(record.created),
            dropped=0,
        )

    def _k(self) -> int:
        try:
            return max(0, int(self._tick()))
        except Exception:  # noqa: BLE001 - the tick is a nicety
            return 0

    # -- the sender thread -----------------------------------------------------------------
    def _send_all(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                return
            try:
                self._publish(msg)  # type: ignore[arg-type]
            except Exception:  # noqa: BLE001 - a closing session: the record is lost, counted
                self._send_errors += 1

    def close(self) -> None:
        """Send the last drop summary and what is queued (waiting up to :data:`CLOSE_TIMEOUT`), then
        stop. Call it, after removing the handler from its logger, before the session closes."""
        with self.lock:  # from here on emit forwards nothing: the summary below is the last word
            if self._closed:
                return
            self._closed = True
            summary = self._summary() if self._pending_drops else None
        try:
            if summary is not None:
                self._queue.put(summary, timeout=CLOSE_TIMEOUT)  # waits for room: the queue may be full
                self.forwarded += 1
                self._pending_drops = 0
            self._queue.put(_STOP, timeout=CLOSE_TIMEOUT)
        except queue.Full:
            pass  # the sender is stuck in a publish: the join below gives up too
        self._thread.join(CLOSE_TIMEOUT)
        super().close()
