"""MCAP recording and reading of an rdlmpc run (no zenoh).

Layout of a recording
---------------------
* one Metadata record per entry of the `metadata` argument (config, versions...),
  and ``rdlmpc.recorder`` (counters) at close;
* per message type two schemas, both encoding ``jsonschema``: ``<SCHEMA>``
  (the msgpack payload map) and ``<SCHEMA>.json`` (its JSON view);
* per key expression, created on first use:
  - raw channel, topic = the Zenoh key, message_encoding ``msgpack``, holding
    the payload bytes exactly as received (metadata ``valid=true``);
  - view channel :func:`view_topic` (``/link/0/estimate``, ``/plant/truth``: the key
    without ``rdlmpc/<run>/v1``, so a Foxglove layout works for every run; the run id is
    in the metadata and in the channel's ``view_of``), message_encoding ``json``:
    ``to_json_dict()`` with NaN/Inf as null (for Foxglove and friends);
* every run event also as a ``foxglove.Log`` on ``/log`` (Foxglove's log panel): the
  node as ``name``, ``event: detail`` as ``message``, a level from the event; and every
  node log record (:class:`~rdlmpc.protocol.messages.NodeLog`, a node's WARNING-and-above
  records, protocol/nodelog.py) there too, with its node, level, text, file and line;
* payloads that fail strict decoding (or sit on a key that does not match
  their type) go, still byte-exact, to a schema-less raw channel with the same
  topic and metadata ``valid=false``, and a JSON note (key, reason, size) to
  ``/rejected``. Nothing received is dropped.

Times
-----
``publish_time`` is when the recorder received the sample (its wall clock, ns), always.
``log_time`` is the same in real time; in lockstep (``sim_clock``) it is simulated time,
``t0 + k Ts`` for a message of tick ``k``, so Foxglove's timeline shows the simulated
seconds evenly (a lockstep run computes 20 s of simulation in a few wall seconds, unevenly).
A sample without a tick (one that does not decode) gets the newest tick's time, and so does a
node log record stamped with an older tick than the newest (the recorder's own records carry
tick 0: it has no tick of its own), so that a log line never sits before what it comments on.
:func:`read_run` returns the receive times.

Durability
----------
:meth:`McapRecorder.flush` closes the chunk in progress, so that everything
written so far sits in complete records on disk; a reader of a file cut
anywhere after that point (SIGKILL) recovers all of it, see :func:`read_run`.
"""

from __future__ import annotations

import io
import json
import logging
import os
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import IO, Any, Callable, Iterator, Mapping

import msgpack  # noqa: F401  (the raw channels are msgpack; kept explicit)
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, Footer, Message as McapMessage, MessageIndex, Metadata, Channel, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.opcode import Opcode
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from .keys import ROOT, VERSION_CHUNK, key_for, key_node, message_type_for_key, parse_key
from .messages import Message, NodeLog, ProtocolError, RunEvent, decode_any
from .wire import wire_tick

__all__ = ["McapRecorder", "RunLog", "read_run", "view_topic", "REJECTED_TOPIC", "LOG_TOPIC", "LOG_SCHEMA",
           "decode_checked", "view_json", "log_json", "foxglove_level", "sim_time", "lockstep_time", "write_views",
           "raw_records", "VIEW_BUDGET", "MAX_PAYLOAD", "VIEWS_COMMAND"]

log = logging.getLogger("rdlmpc")

REJECTED_TOPIC = "/rejected"
LOG_TOPIC = "/log"
#: Foxglove's log message, as JSON Schema (https://docs.foxglove.dev/docs/sdk/schemas/log)
LOG_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time", "description": "Timestamp of log message",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "level": {"type": "integer", "title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": t, "const": i} for i, t in
                            enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}
LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5
#: run events that say something went wrong (the others are INFO)
_WARNING_EVENTS = frozenset({"peer_down", "liveliness_lost", "heartbeat_stale", "restarted", "synchronised"})
_ERROR_EVENTS = frozenset({"failed", "died"})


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
    return _tick_time(sim_clock, type(msg), msg.k, newest)


def _tick_time(sim_clock: tuple[int, float], cls: type[Message], k: int, newest: int | None) -> int:
    t = sim_time(sim_clock, k)
    return max(t, newest) if cls is NodeLog and newest is not None else t


def log_json(msg: RunEvent | NodeLog, t_ns: int) -> bytes:
    """A run event or a node's log record as a foxglove.Log (JSON, :data:`LOG_SCHEMA`), as recorded
    on :data:`LOG_TOPIC`."""
    if isinstance(msg, NodeLog):
        level, text, file, line = foxglove_level(msg.level), msg.text, msg.file, msg.line
    else:
        # the counters shown as they read before they had their own field: ``stopped: {...}``
        said = " ".join(p for p in (msg.detail, json.dumps(msg.counters) if msg.counters else "") if p)
        level, text, file, line = _log_level(msg.event), f"{msg.event}: {said}" if said else msg.event, "", 0
    return json.dumps({"timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
                       "level": level, "message": text, "name": msg.node, "file": file, "line": line}).encode()


def foxglove_level(levelno: int) -> int:
    """foxglove.LogLevel of a Python logging level: a level between two named ones takes the lower."""
    for floor, level in ((logging.CRITICAL, LOG_FATAL), (logging.ERROR, LOG_ERROR), (logging.WARNING, LOG_WARNING),
                         (logging.INFO, LOG_INFO), (logging.DEBUG, LOG_DEBUG)):
        if levelno >= floor:
            return level
    return 0  # UNKNOWN


def _log_level(event: str) -> int:
    if event in _ERROR_EVENTS or event.startswith("log.error"):
        return LOG_ERROR
    if event in _WARNING_EVENTS or event.startswith("log.warning"):
        return LOG_WARNING
    return LOG_INFO
_MAGIC = b"\x89MCAP0\r\n"
_PROFILE = ""  # no well-known profile fits (msgpack + json channels)
_LIBRARY = "rdlmpc.protocol.mcaplog"


def _default_compression() -> str:
    try:
        import zstandard  # noqa: F401

        return "zstd"
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return "lz4"
    except ImportError:
        return "none"


_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


def _check_metadata(name: object, data: object) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise ValueError(f"metadata name must be a non-empty str, got {name!r}")
    if not isinstance(data, Mapping) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in data.items()
    ):
        raise ValueError(f"metadata {name!r} must be a dict[str, str]")
    return dict(data)


#: What the views of the raw records the recorder keeps for its close-time pass may hold in memory
#: [bytes] (payloads plus :data:`_KEPT_OVERHEAD` each); past it the recorder keeps none and the file
#: closes without views, which :data:`VIEWS_COMMAND` makes afterwards (module notes: Views).
VIEW_BUDGET = 512 * 1024 * 1024
#: Python's cost of one kept record besides its payload (the tuple, the ints, the bytes header) [bytes]
_KEPT_OVERHEAD = 200
#: A payload larger than this is rejected at receipt, unread (recorded raw on the invalid channel and
#: noted) [bytes]: far above the largest message of any run this machine can hold (a central
#: certificate of N = 64: ~0.3 MiB), far below what would strain the recorder's memory.
MAX_PAYLOAD = 16 * 1024 * 1024
#: The command that makes a recording's views afterwards (a file cut by SIGKILL, over the budget).
VIEWS_COMMAND = "rdlmpc views"
#: The view pass looks at its stop flag once per this many records.
_STOP_POLL = 256
#: Views of a recording, ``rdlmpc.views`` metadata's ``made``: every raw record has its view, some, none.
VIEWS_ALL, VIEWS_PARTIAL, VIEWS_NONE = "all", "partial", "none"

_UNSEEN = object()  # a key not looked at yet (None: a key without a receipt check)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9  # a message record's length without its data


class _Appender:
    """Message records into mcap's Writer's open chunk, without its per-message Python.

    ``Writer.add_message`` builds a record object and writes it field by field (about 4 µs a message
    here, a third of the raw path, docs/performance.md); this writes the same bytes in one
    ``struct.pack`` and updates the same statistics and message index, so the file is byte for byte
    what ``add_message`` writes (``tests/test_mcaplog.py`` compares them). It reaches into the
    Writer's private state (name-mangled attributes of mcap 1.x): :attr:`ok` is False when they are
    not what it expects (another mcap), and the recorder then calls ``add_message``.
    """

    def __init__(self, writer: Writer, chunk_size: int) -> None:
        self._writer, self._chunk_size = writer, chunk_size
        self._stats = getattr(writer, "_Writer__statistics", None)
        self._chunks = getattr(writer, "_Writer__chunk_builder", None)
        rb = getattr(self._chunks, "record_writer", None)
        self.ok = (isinstance(self._stats, Statistics) and type(self._chunks) is ChunkBuilder
                   and type(rb) is RecordBuilder and isinstance(getattr(rb, "_buffer", None), io.BytesIO))

    def add(self, cid: int, seq: int, log_time: int, publish_time: int, data: bytes) -> None:
        st, cb = self._stats, self._chunks
        assert st is not None and cb is not None
        # Writer.add_message's statistics
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[cid] += 1
        st.message_count += 1
        # ChunkBuilder.add_message's chunk times and message index, then Message.write's bytes
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        buf = cb.record_writer._buffer
        index = cb.message_indices.get(cid)
        if index is None:
            index = cb.message_indices[cid] = MessageIndex(channel_id=cid, records=[])
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), cid, seq, log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:  # Writer.__maybe_finalize_chunk
            self._writer.flush()


class _Receipt:
    """What every valid payload on one key begins with (:meth:`Message.wire_head`), and the bytes
    after its tick (the link or node its key names), for the check at receipt."""

    __slots__ = ("cls", "head", "after")

    def __init__(self, cls: type[Message], head: bytes, after: bytes) -> None:
        self.cls, self.head, self.after = cls, head, after


def _receipt_for(key: str, run: str | None, n_links: int | None) -> _Receipt | None:
    """The receipt check of ``key``; None for a key no valid message of run ``run`` is sent on (the
    strict decode's to reject, with its reason)."""
    try:
        info = parse_key(key, run)
        cls = message_type_for_key(key)
        node = key_node(key)
    except ProtocolError:
        return None
    if cls is None:
        return None
    pack = msgpack.Packer(use_bin_type=True).pack
    if node is not None:  # heartbeats, events, log records: their node follows the tick
        after = pack("node") + pack(node)
    elif info.link is not None:  # a link's (or the central controller's, -1) data: its link follows the tick
        if n_links is not None and info.link >= n_links:
            return None
        after = pack("link") + pack(info.link)
    else:  # the plant's truth and stats
        after = b""
    return _Receipt(cls, cls.wire_head(info.run), after)


class McapRecorder:
    """Record the samples of a run to an MCAP file, as received.

    Parameters
    ----------
    path : str or os.PathLike
        File to create (truncated if it exists).
    metadata : dict[str, dict[str, str]]
        Metadata records written first (e.g. ``{"config": {...}}``).
    chunk_size : int
        Uncompressed chunk size at which mcap closes a chunk by itself [bytes].
    compression : {"zstd", "lz4", "none"}, optional
        Default: zstd if available, else lz4, else none.
    run : str, optional
        If given, samples of another run are recorded as rejected.
    n_links : int, optional
        If given, out-of-range link indices are recorded as rejected.
    flush_interval : float or None
        :meth:`write` and :meth:`maybe_flush` flush when this many seconds
        (monotonic) passed since the last flush; None disables it.
    fsync : bool
        Also ``os.fsync`` on flush (survives power loss, not only SIGKILL).
    sim_clock : (int, float), optional
        ``(t0_ns, Ts)``: in lockstep, ``log_time`` is ``t0 + k Ts`` (module notes).
    views : {"close", "live"}
        When the JSON views (and ``/log``, and the strict decode's ``/rejected`` notes) are made:
        ``close``, from the raw records kept in memory, by :meth:`close` (module notes: Views);
        ``live``, with each raw record (the recorder before issue 15; ``rdlmpc views`` uses it).
    view_budget : int or None
        With ``views="close"``: the memory the kept records may take [bytes]; None: no limit.

    Notes
    -----
    :meth:`write` never raises: a payload that does not decode is recorded raw
    and counted in ``rejected``. The first I/O failure (disk full, file too large,
    a vanished mount) sets :attr:`failed` to one line naming the file and the
    error; from then on nothing more is written (each write counts in
    ``io_errors``), since a writer whose chunk was cut mid-record cannot append
    anything readable. Every chunk flushed before stays readable, and
    :meth:`close` never raises.
    Not thread-safe: call it from one thread (or hold a lock).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: Mapping[str, Mapping[str, str]],
        chunk_size: int = 256 * 1024,
        compression: str | None = None,
        run: str | None = None,
        n_links: int | None = None,
        flush_interval: float | None = 1.0,
        fsync: bool = True,
        sim_clock: tuple[int, float] | None = None,
        views: str = "close",
        view_budget: int | None = VIEW_BUDGET,
    ) -> None:
        compression = _default_compression() if compression is None else compression
        if compression not in _COMPRESSION:
            raise ValueError(
                f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}"
            )
        if views not in ("close", "live"):
            raise ValueError(f"views must be 'close' or 'live', got {views!r}")
        checked = {name: _check_metadata(name, data) for name, data in metadata.items()}
        self.path = os.fspath(path)
        self.compression = compression
        self._run = run
        self._n_links = n_links
        self._flush_interval = flush_interval
        self._fsync = fsync
        self._sim_clock = sim_clock
        self._sim_now: int | None = None  # the newest tick's simulated time (ns), for samples without one
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
        )
        self._appender = _Appender(self._writer, chunk_size)
        self._writer.start(profile=_PROFILE, library=_LIBRARY)
        self._schemas: dict[type, tuple[int, int]] = {}
        self._channels: dict[tuple[str, str], int] = {}  # (kind, topic) -> id
        self._seq: Counter[int] = Counter()
        self._receipts: dict[str, _Receipt | None] = {}
        self.live_views = views == "live"
        self._view_budget = view_budget
        #: the raw records waiting for their views (key, payload, log time, publish time); None once
        #: over the budget
        self._kept: list[tuple[str, bytes, int, int]] | None = [] if views == "close" else None
        self._kept_bytes = 0
        self._views_made: str | None = None
        self.counts: Counter[str] = Counter()  # messages per channel topic
        self.written = 0
        #: messages written, by type name (what the recorder compares with the nodes' ``sent.*``)
        self.by_type: Counter[str] = Counter()
        self.rejected = 0
        self.views = 0  #: raw records with their view written
        self.rejected_late = 0  #: of ``rejected``: raw records the close-time pass found invalid
        self.io_errors = 0
        self.last_error: str = ""
        self.failed: str | None = None  #: the first I/O failure, one line (see the class notes)
        self._pending = False
        self._closed = False
        for name, data in checked.items():
            self._writer.add_metadata(name, data)
        self._last_flush = time.monotonic()
        self.flush()

    # -- context manager ------------------------------------------------------

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- registration -----------------------------------------------------------

    def _schema_ids(self, cls: type[Message]) -> tuple[int, int]:
        ids = self._schemas.get(cls)
        if ids is None:
            raw = self._writer.register_schema(
                cls.SCHEMA, SchemaEncoding.JSONSchema, json.dumps(cls.json_schema()).encode()
            )
            view = self._writer.register_schema(
                cls.SCHEMA + ".json",
                SchemaEncoding.JSONSchema,
                json.dumps(cls.json_schema(view=True)).encode(),
            )
            ids = self._schemas[cls] = (raw, view)
        return ids

    def _channel(self, kind: str, topic: str, cls: type[Message] | None, of: str = "") -> int:
        cid = self._channels.get((kind, topic))
        if cid is not None:
            return cid
        if kind == "raw":
            assert cls is not None
            cid = self._writer.register_channel(
                topic, MessageEncoding.MessagePack, self._schema_ids(cls)[0], {"valid": "true"}
            )
        elif kind == "view":
            assert cls is not None
            cid = self._writer.register_channel(
                topic, MessageEncoding.JSON, self._schema_ids(cls)[1], {"view_of": of}
            )
        elif kind == "log":
            schema = self._writer.register_schema("foxglove.Log", SchemaEncoding.JSONSchema, json.dumps(LOG_SCHEMA).encode())
            cid = self._writer.register_channel(topic, MessageEncoding.JSON, schema, {})
        elif kind == "invalid":
            cid = self._writer.register_channel(topic, MessageEncoding.MessagePack, 0, {"valid": "false"})
        else:  # "note"
            cid = self._writer.register_channel(topic, MessageEncoding.JSON, 0, {})
        self._channels[(kind, topic)] = cid
        return cid

    def _add(self, cid: int, topic: str, log_time: int, data: bytes, publish_time: int) -> None:
        self._seq[cid] += 1
        seq = self._seq[cid] & 0xFFFFFFFF
        if self._appender.ok:
            self._appender.add(cid, seq, log_time, publish_time, data)
        else:  # an mcap whose Writer is not the one _Appender knows
            self._writer.add_message(channel_id=cid, log_time=log_time, data=data, publish_time=publish_time,
                                     sequence=seq)
        self.counts[topic] += 1
        self._pending = True

    # -- writing ----------------------------------------------------------------

    def write(
        self,
        key: str,
        payload: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> bool:
        """Record one sample.

        With ``views="close"`` a payload that passes the receipt check (module notes: Views) is
        written raw and kept for :meth:`close`; anything else, and every payload with
        ``views="live"``, is strictly decoded here (:meth:`_write_decoded`).

        Parameters
        ----------
        key : str
            Zenoh key expression it arrived on.
        payload : bytes
            Payload exactly as received.
        log_time_ns : int
            Reception time [ns]: the record's ``publish_time``, and its ``log_time`` unless
            the recorder has a ``sim_clock``.
        publish_time_ns : int, optional
            Overrides the record's ``publish_time`` (defaults to `log_time_ns`).

        Returns
        -------
        bool
            True if the payload passed the check (receipt or strict) and was written.
        """
        if self._closed or self.failed is not None:
            self.io_errors += 1
            self.last_error = self.failed or "write after close"
            return False
        try:
            payload = bytes(payload)
            log_time = int(log_time_ns)
            publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
            key = str(key)
        except Exception as exc:  # noqa: BLE001 - never raise into the node loop
            self.io_errors += 1
            self.last_error = f"bad arguments: {exc!r}"
            return False
        try:
            if len(payload) > MAX_PAYLOAD:
                ok = self._reject(key, payload, log_time, publish_time,
                                  f"size: {len(payload)} bytes, more than {MAX_PAYLOAD}")
            elif not self.live_views and self._received(key, payload, log_time, publish_time):
                ok = True
            else:
                ok = self._write_decoded(key, payload, log_time, publish_time)
            self.maybe_flush()
        except OSError as exc:  # disk full, file too large: the recording cannot go on
            self._fail(exc)
            return False
        except Exception as exc:  # noqa: BLE001 - never raise into the node loop
            self.io_errors += 1
            self.last_error = repr(exc)
            return False
        return ok

    def _received(self, key: str, payload: bytes, log_time: int, publish_time: int) -> bool:
        """The raw path: write and keep ``payload`` if its envelope is what its key's type, run and
        link or node say, and its tick reads; False (nothing written) for the strict path to judge."""
        rc = self._receipts.get(key, _UNSEEN)
        if rc is _UNSEEN:
            rc = self._receipts[key] = _receipt_for(key, self._run, self._n_links)
        if rc is None or not payload.startswith(rc.head):  # type: ignore[union-attr]
            return False
        tick = wire_tick(payload, len(rc.head))  # type: ignore[union-attr]
        if tick is None or not payload.startswith(rc.after, tick[1]):  # type: ignore[union-attr]
            return False
        cls = rc.cls  # type: ignore[union-attr]
        if self._sim_clock is not None:
            log_time = _tick_time(self._sim_clock, cls, tick[0], self._sim_now)
            self._sim_now = max(self._sim_now or log_time, log_time)
        self._add(self._channel("raw", key, cls), key, log_time, payload, publish_time)
        self.written += 1
        self.by_type[cls.__name__] += 1
        self._keep(key, payload, log_time, publish_time)
        return True

    def _keep(self, key: str, payload: bytes, log_time: int, publish_time: int) -> None:
        kept = self._kept
        if kept is None:
            return
        self._kept_bytes += len(payload) + _KEPT_OVERHEAD
        if self._view_budget is not None and self._kept_bytes > self._view_budget:
            self._kept = None  # all or none: a file with the views of a prefix would look complete
            return
        kept.append((key, payload, log_time, publish_time))

    def _write_decoded(self, key: str, payload: bytes, log_time: int, publish_time: int) -> bool:
        """The strict path: decode, then the raw record and its views, or the rejection."""
        try:
            msg = decode_checked(key, payload, run=self._run, n_links=self._n_links)
            view = view_json(msg)
        except Exception as exc:  # noqa: BLE001 - anything undecodable is data
            reason = str(exc) if isinstance(exc, ProtocolError) else repr(exc)
            return self._reject(key, payload, log_time, publish_time, reason)
        cls = type(msg)
        if self._sim_clock is not None:
            log_time = lockstep_time(self._sim_clock, msg, self._sim_now)
            self._sim_now = max(self._sim_now or log_time, log_time)
        self._add(self._channel("raw", key, cls), key, log_time, payload, publish_time)
        self._add_views(key, msg, view, log_time, publish_time)
        self.written += 1
        self.by_type[cls.__name__] += 1
        return True

    def _reject(self, key: str, payload: bytes, log_time: int, publish_time: int, reason: str) -> bool:
        if self._sim_now is not None:
            log_time = self._sim_now
        self._add(self._channel("invalid", key, None), key, log_time, payload, publish_time)
        self._note(key, payload, log_time, publish_time, reason)
        return False

    def _note(self, key: str, payload: bytes, log_time: int, publish_time: int, reason: str) -> None:
        note = json.dumps({"key": key, "reason": reason, "size": len(payload)}).encode()
        self._add(self._channel("note", REJECTED_TOPIC, None), REJECTED_TOPIC, log_time, note, publish_time)
        self.rejected += 1

    def _add_views(self, key: str, msg: Message, view: bytes, log_time: int, publish_time: int) -> None:
        vtopic = view_topic(key)
        self._add(self._channel("view", vtopic, type(msg), of=key), vtopic, log_time, view, publish_time)
        if isinstance(msg, (RunEvent, NodeLog)):
            self._add(self._channel("log", LOG_TOPIC, None), LOG_TOPIC, log_time, log_json(msg, log_time),
                      publish_time)
        self.views += 1

    def make_views(self, should_stop: Callable[[], bool] | None = None) -> str:
        """The close-time pass: each kept raw record strictly decoded, its views written (or its
        rejection noted on ``/rejected``), in arrival order; then the ``rdlmpc.views`` metadata.
        :meth:`close` calls it; call it first to pass ``should_stop`` (checked every
        :data:`_STOP_POLL` records: a signal ends the pass, the file still closes cleanly).

        Returns
        -------
        str
            :data:`VIEWS_ALL`, :data:`VIEWS_PARTIAL` or :data:`VIEWS_NONE` (also in the metadata); with
            ``views="live"`` always :data:`VIEWS_ALL`.
        """
        if self._views_made is not None:  # close after make_views
            return self._views_made
        if self._closed or self.failed is not None:
            return VIEWS_NONE
        kept, self._kept = self._kept, None
        self.live_views = True  # what is written after the pass: strictly, with its views
        done, t0, c0 = 0, time.monotonic(), time.process_time()
        if kept is not None:
            try:
                for done, (key, payload, log_time, publish_time) in enumerate(kept):
                    if should_stop is not None and done % _STOP_POLL == 0 and should_stop():
                        break
                    try:
                        msg = decode_checked(key, payload, run=self._run, n_links=self._n_links)
                        view = view_json(msg)
                    except Exception as exc:  # noqa: BLE001 - anything undecodable is data
                        self._note(key, payload, log_time, publish_time,
                                   str(exc) if isinstance(exc, ProtocolError) else repr(exc))
                        self.rejected_late += 1
                        continue
                    self._add_views(key, msg, view, log_time, publish_time)
                else:
                    done = len(kept)
            except OSError as exc:
                self._fail(exc)
                return VIEWS_NONE
        without = self.written - self.views - self.rejected_late
        made = VIEWS_ALL if without == 0 else VIEWS_NONE if self.views == 0 and self.written else VIEWS_PARTIAL
        self._views_made = made
        if made != VIEWS_ALL:
            why = (f"the raw records took more than the recorder's {self._view_budget // 2**20} MiB for them"
                   if kept is None else "stopped by a signal" if done < len(kept) else "")
            log.warning("%s: %d of %d messages have no JSON view (%s); make them: %s %s", self.path, without,
                        self.written, why, VIEWS_COMMAND, self.path)
        self.add_metadata("rdlmpc.views", {"made": made, "views": str(self.views), "without_view": str(without),
                                           "command": VIEWS_COMMAND, "seconds": f"{time.monotonic() - t0:.3f}",
                                           "cpu_seconds": f"{time.process_time() - c0:.3f}"})
        return made

    def _fail(self, exc: OSError) -> None:
        self.io_errors += 1
        if self.failed is None:
            self.failed = f"cannot write {self.path}: {exc.strerror or exc}"
        self.last_error = self.failed

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write one more Metadata record (e.g. a result summary); nothing after an I/O failure."""
        checked = _check_metadata(name, data)
        if self.failed is not None or self._closed:
            return
        try:
            self._writer.add_metadata(name, checked)
        except OSError as exc:
            self._fail(exc)
            return
        self._pending = True

    def maybe_flush(self, now: float | None = None) -> bool:
        """Flush if `flush_interval` passed since the last flush.

        Call it from a timer too: :meth:`write` only checks when data arrives.

        Returns
        -------
        bool
            Whether a flush happened.
        """
        if self._flush_interval is None or not self._pending or self._closed or self.failed is not None:
            return False
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self._flush_interval:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Make everything written so far durable as complete MCAP records.

        Closes the chunk in progress (``Writer.flush()`` in mcap >= 1.2; on older
        versions the name-mangled private ``Writer.__finalize_chunk``), then
        flushes the file object and, if `fsync`, the OS buffers.
        """
        if self._closed or self.failed is not None:
            return
        w = self._writer
        try:
            if hasattr(w, "flush"):
                w.flush()
            else:  # pragma: no cover - mcap < 1.2 has no public flush
                w._Writer__finalize_chunk()  # type: ignore[attr-defined]
                w._Writer__flush()  # type: ignore[attr-defined]
            self._file.flush()
        except OSError as exc:
            self._fail(exc)
            return
        if self._fsync:
            try:
                os.fsync(self._file.fileno())
            except (OSError, io.UnsupportedOperation):
                pass
        self._pending = False
        self._last_flush = time.monotonic()

    def stats(self) -> dict[str, int]:
        """Counters, e.g. for a Heartbeat: written, rejected, views, io_errors, channels."""
        return {
            "written": self.written,
            "rejected": self.rejected,
            "views": self.views,
            "io_errors": self.io_errors,
            "channels": len(self._channels),
        }

    def close(self) -> None:
        """Make the views (:meth:`make_views`, if not done), write the counters, the summary and the
        index, and close the file."""
        if self._closed:
            return
        try:
            if self.failed is None:
                self.make_views()
            if self.failed is None:
                summary = {k: str(v) for k, v in self.stats().items()}
                summary.update({f"count:{t}": str(n) for t, n in sorted(self.counts.items())})
                self._writer.add_metadata("rdlmpc.recorder", summary)
                self._writer.finish()
        except OSError as exc:  # the footer did not fit: the chunks before it are still readable
            self._fail(exc)
        finally:
            self._closed = True
            try:
                self._file.close()
            except OSError as exc:  # the buffer's last bytes did not fit either
                self._fail(exc)


# ------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------


@dataclass
class RunLog:
    """Everything recovered from one recording.

    Attributes
    ----------
    metadata : dict[str, dict[str, str]]
    messages : list of (key, received_ns, Message)
        Valid samples in file order, decoded with the current definitions, with the
        recorder's receive time (the record's ``publish_time``).
    counts : dict[str, int]
        Messages per channel topic (raw keys, views such as ``/link/0/estimate``,
        ``/log``, ``/rejected``).
    truncated : bool
        The file has no footer (recorder killed); read linearly.
    lost_bytes : int
        Bytes after the last complete record (0 if not truncated).
    undecodable : int
        Raw samples that do not decode (recorded as rejected, or failing now).
    rejected : list of (key, received_ns, bytes)
        Those raw payloads.
    """

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: list[tuple[str, int, Message]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False
    lost_bytes: int = 0
    undecodable: int = 0
    rejected: list[tuple[str, int, bytes]] = field(default_factory=list)

    def of_type(self, cls: type[Message]) -> list[tuple[str, int, Message]]:
        """The messages of one type."""
        return [m for m in self.messages if type(m[2]) is cls]


def _is_raw(channel: Channel) -> bool:
    return channel.message_encoding == MessageEncoding.MessagePack and not channel.topic.startswith("/")


def _collect(log: RunLog, channel: Channel, log_time: int, data: bytes) -> None:
    log.counts[channel.topic] = log.counts.get(channel.topic, 0) + 1
    if not _is_raw(channel):
        return
    if channel.metadata.get("valid") == "false":
        log.rejected.append((channel.topic, log_time, bytes(data)))
        return
    try:
        msg = decode_any(bytes(data))
    except ProtocolError:
        log.rejected.append((channel.topic, log_time, bytes(data)))
        return
    log.messages.append((channel.topic, log_time, msg))


def _last_complete_record(data: bytes) -> tuple[int, bool]:
    """End offset of the last complete top-level record, and whether a footer was seen."""
    pos = len(_MAGIC)
    n = len(data)
    while pos + 9 <= n:
        opcode = data[pos]
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        end = pos + 9 + length
        if end > n:
            break
        pos = end
        if opcode == Opcode.FOOTER:  # the closing magic follows
            return pos, pos + len(_MAGIC) <= n and data[pos : pos + 8] == _MAGIC
    return pos, False


def _read_linear(data: bytes, log: RunLog, sink: Callable[[Channel, Any], None]) -> None:
    # Frame the top-level records by hand first: the mcap stream reader raises
    # on the first short read and cannot tell us where the good part ends.
    end, complete = _last_complete_record(data)
    log.truncated = not complete
    log.lost_bytes = 0 if complete else len(data) - end
    channels: dict[int, Channel] = {}
    reader = StreamReader(io.BytesIO(data[:end]), skip_magic=False, emit_chunks=True)
    records: Iterator[Any] = reader.records
    while True:
        try:
            record = next(records)
        except StopIteration:
            break
        except McapError:  # EndOfFile after the last complete record
            break
        except Exception:  # noqa: BLE001 - a damaged record: keep what came before
            log.truncated = True
            break
        try:
            batch = breakup_chunk(record) if isinstance(record, Chunk) else [record]
        except Exception:  # noqa: BLE001 - a damaged chunk: keep what came before
            log.truncated = True
            break
        for r in batch:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, McapMessage):
                ch = channels.get(r.channel_id)
                if ch is not None:
                    sink(ch, r)
            elif isinstance(r, Metadata):
                log.metadata[r.name] = dict(r.metadata)
        if isinstance(record, Footer):
            break


def read_run(path: str | os.PathLike) -> RunLog:
    """Read a recording, including one cut short by a killed recorder.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    RunLog

    Notes
    -----
    A complete file is read with the indexed ``mcap.reader.make_reader``; if
    that fails (no footer/summary) the file is read linearly and every message
    in every complete chunk is returned.
    """
    log = RunLog()
    _read(path, log, lambda channel, message: _collect(log, channel, message.publish_time, message.data))
    log.undecodable = len(log.rejected)
    return log


def raw_records(path: str | os.PathLike) -> tuple[RunLog, list[tuple[str, int, int, bytes]]]:
    """The raw records of a recording, complete or cut short, in file order: ``(key, log_time,
    publish_time, payload)``, valid or not, nothing decoded; and a :class:`RunLog` with the file's
    metadata and whether it was truncated (no messages)."""
    log = RunLog()
    out: list[tuple[str, int, int, bytes]] = []

    def sink(channel: Channel, message: Any) -> None:
        if _is_raw(channel):
            out.append((channel.topic, message.log_time, message.publish_time, bytes(message.data)))

    _read(path, log, sink)
    return log, out


def _read(path: str | os.PathLike, log: RunLog, sink: Callable[[Channel, Any], None]) -> None:
    with open(path, "rb") as f:
        head = f.read(len(_MAGIC))
        if len(head) < len(_MAGIC):
            if _MAGIC.startswith(head):  # killed before the header was written
                log.truncated = True
                log.lost_bytes = len(head)
                return
        if head != _MAGIC:
            raise ProtocolError("mcap", f"not an MCAP file: {os.fspath(path)!r}")
        f.seek(0)
        seen: list[tuple[Channel, Any]] = []
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary")
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                seen.append((channel, message))
            metadata = {md.name: dict(md.metadata) for md in reader.iter_metadata()}
        except Exception:  # noqa: BLE001 - truncated/corrupt: fall back (nothing given to `sink` yet)
            f.seek(0)
            _read_linear(f.read(), log, sink)
            return
    for channel, message in seen:
        sink(channel, message)
    log.metadata.update(metadata)


def recorded_count(path: str | os.PathLike, topic: str) -> int | None:
    """Messages recorded on raw channel ``topic``, from a finished file's summary (cheap: no message is
    read); None when the file has no summary (the recorder did not close it)."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - not MCAP, truncated, unreadable: no summary to trust
        return None
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return sum(counts.get(cid, 0) for cid, ch in summary.channels.items() if ch.topic == topic and _is_raw(ch))


def write_views(src: str | os.PathLike, dst: str | os.PathLike) -> McapRecorder:
    """``rdlmpc views``: a complete copy of recording ``src`` at ``dst`` with every view.

    For a file without its views (cut by SIGKILL, or past the recorder's :data:`VIEW_BUDGET`, or
    whose view pass a signal stopped): every raw record of ``src`` (all of them for a complete
    file; every complete chunk's for a truncated one), byte for byte with its times, each strictly
    decoded with its views, the rejected ones noted; the metadata of ``src`` but the recorder's
    counters, which are the copy's. Returns the closed recorder (its counters); raises
    ProtocolError for a file that is not MCAP and OSError for one it cannot read or write.
    """
    log, records = raw_records(src)
    meta = {name: md for name, md in log.metadata.items() if name not in ("rdlmpc.recorder", "rdlmpc.views")}
    run = log.metadata.get("rdlmpc.config", {}).get("run")
    n_agents = log.metadata.get("rdlmpc.model", {}).get("n_agents", "")
    rec = McapRecorder(dst, metadata=meta, run=run, n_links=int(n_agents) if n_agents.isdigit() else None,
                       flush_interval=None, fsync=False, views="live")
    with rec:
        for key, log_time, publish_time, payload in records:
            rec.write(key, payload, log_time, publish_time)
        rec.add_metadata("rdlmpc.views.source", {"path": os.fspath(src), "truncated": str(log.truncated).lower(),
                                                 "lost_bytes": str(log.lost_bytes)})
    return rec
