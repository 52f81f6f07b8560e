"""MCAP recording and reading of an rdlmpc run (no zenoh).

Layout of a recording
---------------------
* one Metadata record per entry of the `metadata` argument (config, versions...),
  and ``rdlmpc.recorder`` (counters) at close;
* per message type two schemas, both encoding ``jsonschema``: ``<SCHEMA>``
  (the msgpack payload map) and ``<SCHEMA>.json`` (its JSON view);
* per key expression, created on first use:
  - raw channel, topic = the Zenoh key, message_encoding ``msgpack``, holding
    the payload bytes exactly as received (metadata ``valid=true``: it passed the
    check at receipt, see Views; the strict decode's verdict is on ``/rejected``);
  - view channel :func:`view_topic` (``/link/0/estimate``, ``/plant/truth``: the key
    without ``rdlmpc/<run>/v1``, so a Foxglove layout works for every run; the run id is
    in the metadata and in the channel's ``view_of``), message_encoding ``json``:
    ``to_json_dict()`` with NaN/Inf as null (for Foxglove and friends);
* every run event also as a ``foxglove.Log`` on ``/log`` (Foxglove's log panel): the
  node as ``name``, ``event: detail`` as ``message``, a level from the event; and every
  node log record (:class:`~rdlmpc.protocol.messages.NodeLog`, a node's WARNING-and-above
  records, protocol/nodelog.py) there too, with its node, level, text, file and line;
* payloads refused at receipt (a key no message is sent on, an envelope of another type,
  run, link or node, more than :data:`MAX_PAYLOAD` bytes) and those that fail strict decoding
  go, still byte-exact, to a schema-less raw channel with the same topic and metadata
  ``valid=false``, and a JSON note (key, reason, size) to ``/rejected``; a payload that passed
  the receipt check and fails the strict decode at close stays on its raw channel and gets
  its note. Nothing received is dropped;
* ``rdlmpc.views`` (metadata, at close): ``made`` (``all``, ``partial``, ``none``), ``views``,
  ``without_view``, the command that makes the missing ones, the pass's ``seconds`` and
  ``cpu_seconds``.

Views
-----
During the run (``views="close"``, the recorder's) :meth:`McapRecorder.write_many` (a burst at a
time; :meth:`McapRecorder.write`, one sample) writes each payload as one raw record after a check
that reads no further than its envelope: its key is one messages are sent on (parsed once per
key), its first bytes are those every payload of
the key's type, run and link or node begins with (:meth:`Message.wire_head`, one comparison),
its tick reads (:func:`~rdlmpc.protocol.wire.wire_tick`: the lockstep ``log_time``), its size is
at most :data:`MAX_PAYLOAD`. It is counted by type (``by_type``, what the recorder compares with
the nodes' ``sent`` counts) and kept in memory. A payload that fails the check is strictly
decoded there and then (rare: a malformed one is rejected with the decode's reason, a valid one
gets its views at once). :meth:`McapRecorder.close` (or :meth:`McapRecorder.make_views` first,
to pass a stop flag) decodes each kept payload strictly, in arrival order, and appends its views
(and ``/log``, and the ``/rejected`` note of a body that does not decode) in chunks after the raw
ones, with the raw record's times: MCAP allows chunks whose log times overlap, and the indexed
readers (mcap's, Foxglove) merge them by log time. The views cost the same CPU as before, once
the run is over, and the file keeps its guarantees: every raw record flushed at least once a
second; every view of a complete run.

The kept payloads may take :data:`VIEW_BUDGET` bytes; past it the recorder keeps none (all or
none: views of a prefix would look complete) and the file closes with its raw records only,
``made = none`` and a one-line warning. A file cut by SIGKILL has no views either. Both get
theirs from ``rdlmpc views FILE`` (:func:`write_views`: a complete copy, every raw record with
its views). ``views="live"`` makes each view as its raw record is written (``rdlmpc views`` uses
it); the live view (``rdlmpc run --live``) is a process of its own
and needs neither.

Times
-----
``publish_time`` is when the sample reached the run's router (the timestamp the router gives it, its
wall clock, ns; the recorder's clock when it takes the sample, if the router stamps none), always.
``log_time`` is the same in real time; in lockstep (``sim_clock``) it is simulated time,
``t0 + k Ts`` for a message of tick ``k``, so Foxglove's timeline shows the simulated
seconds evenly (a lockstep run computes 20 s of simulation in a few wall seconds, unevenly).
A sample without a tick (one that does not decode) gets the newest tick's time, and so does a
node log record stamped with an older tick than the newest (the recorder's own records carry
tick 0: it has no tick of its own), so that a log line never sits before what it comments on.
:func:`read_run` returns these receive times.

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
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from typing import IO, Callable, Mapping

from mcap.writer import CompressionType, Writer

from .fields import ProtocolError
from .mcapchannels import Channels
from .mcapraw import UNSEEN, Appender, Receipt, receipt_for
from .mcapread import raw_records
from .mcapview import (
    LOG_CHANNEL_TOPIC,
    REJECTED_TOPIC,
    decode_checked,
    lockstep_time,
    log_json,
    recorded_view_units,
    sim_time,
    view_json,
    view_topic,
)
from .messages import NodeLog, RunEvent
from .wire import Message, wire_tick

__all__ = ["McapRecorder", "write_views", "VIEW_BUDGET", "MAX_PAYLOAD", "VIEWS_COMMAND"]

log = logging.getLogger("rdlmpc")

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
    if not isinstance(data, Mapping) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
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
#: certificate of N = 64, a fraction of a megabyte), far below what would strain the recorder's memory.
MAX_PAYLOAD = 16 * 1024 * 1024
#: The command that makes a recording's views afterwards (a file cut by SIGKILL, over the budget).
VIEWS_COMMAND = "rdlmpc views"
#: The view pass looks at its stop flag once per this many records.
_STOP_POLL = 256
#: Views of a recording, ``rdlmpc.views`` metadata's ``made``: every raw record has its view, some, none.
VIEWS_ALL, VIEWS_PARTIAL, VIEWS_NONE = "all", "partial", "none"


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
        ``live``, with each raw record (``rdlmpc views`` uses it).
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

    #: :func:`write_views`: the source file's Integrity (protocol/mcapcheck.py); None for a recorder of a run
    source_integrity = None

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
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if views not in ("close", "live"):
            raise ValueError(f"views must be 'close' or 'live', got {views!r}")
        checked = {name: _check_metadata(name, data) for name, data in metadata.items()}
        self.path = os.fspath(path)
        self.compression = compression
        self._run, self._n_links = run, n_links
        self._flush_interval, self._fsync = flush_interval, fsync
        # the newest tick's simulated time (ns), for samples without one
        self._sim_clock, self._sim_now = sim_clock, None
        self._file: IO[bytes] = open(self.path, "wb")
        # the data-section CRC covers what the chunk CRCs do not (header, schemas, channels, metadata): mcapcheck.py
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression], enable_data_crcs=True
        )
        self._appender = Appender(self._writer, chunk_size)
        self._writer.start(profile=_PROFILE, library=_LIBRARY)
        self._seq: Counter[int] = Counter()
        self._receipts: dict[str, Receipt | None] = {}
        self.live_views, self._view_budget = views == "live", view_budget
        #: (key, payload, log time, publish time) of the raw records waiting for their views; None past the budget
        self._kept: list[tuple[str, bytes, int, int]] | None = [] if views == "close" else None
        self._kept_bytes, self._views_made = 0, None  # the payloads' bytes (and overhead); make_views's verdict
        self.counts: Counter[str] = Counter()  # messages per channel topic
        self.written = 0
        #: messages written, by type name (what the recorder compares with the nodes' ``sent.*``)
        self.by_type: Counter[str] = Counter()
        self.rejected = 0
        #: raw records with their view written; of ``rejected``, those the close-time pass found invalid
        self.views = self.rejected_late = 0
        self.io_errors = 0
        self.last_error: str = ""
        self.failed: str | None = None  #: the first I/O failure, one line (see the class notes)
        self._pending = False
        self._closed = False
        for name, data in checked.items():
            self._writer.add_metadata(name, data)
        # each view channel's units from the recorded config
        self._channels = Channels(self._writer, recorded_view_units(checked))
        self._channel = self._channels.channel
        self._last_flush = time.monotonic()
        self.flush()

    # -- context manager ------------------------------------------------------

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _add(self, cid: int, topic: str, log_time: int, data: bytes, publish_time: int) -> None:
        self._seq[cid] += 1
        self._appender.add(cid, self._seq[cid] & 0xFFFFFFFF, log_time, publish_time, data)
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
        if not self.live_views:
            return self.write_many(((key, payload, log_time, publish_time),)) == 1
        try:
            ok = self._strict(key, payload, log_time, publish_time)
            self.maybe_flush()
        except OSError as exc:  # disk full, file too large: the recording cannot go on
            self._fail(exc)
            return False
        except Exception as exc:  # noqa: BLE001 - never raise into the node loop
            self.io_errors += 1
            self.last_error = repr(exc)
            return False
        return ok

    def _strict(self, key: str, payload: bytes, log_time: int, publish_time: int) -> bool:
        if len(payload) > MAX_PAYLOAD:
            reason = f"size: {len(payload)} bytes, more than {MAX_PAYLOAD}"
            return self._reject(key, payload, log_time, publish_time, reason)
        return self._write_decoded(key, payload, log_time, publish_time)

    def write_many(self, samples: Iterable[tuple[str, bytes, int, int]]) -> int:
        """Record samples ``(key, payload, log_time_ns, publish_time_ns)``, in order, as :meth:`write`
        records each (the same records, checks and counts), with the raw path's per-sample work in one
        loop and the message records written together (the recorder's drain: a burst at a time).

        Returns
        -------
        int
            How many passed the check (receipt or strict) and were written.
        """
        if self._closed or self.failed is not None or self.live_views:
            return sum(self.write(*sample) for sample in samples)
        w0, it = self.written, iter(samples)
        while True:
            try:
                self._received(it)
                self.maybe_flush()
                return self.written - w0
            except OSError as exc:  # disk full, file too large: nothing more is written, each counted
                self._fail(exc)
                for sample in it:
                    self.write(*sample)
                return self.written - w0
            except Exception as exc:  # noqa: BLE001 - never raise into the node loop: that sample is lost, counted
                self.io_errors += 1
                self.last_error = repr(exc)

    def _received(self, it: Iterator[tuple[str, bytes, int, int]]) -> None:
        """The raw path of :meth:`write_many`, over what is left of ``it``: each payload whose envelope is
        what its key's type, run and link or node say, whose tick reads and whose size is at most
        :data:`MAX_PAYLOAD` is written raw and kept, the others go the strict path (:meth:`_strict`) in
        their place."""
        receipts, seqs, by_type, counts = self._receipts, self._seq, self.by_type, self.counts
        sim, kept, budget = self._sim_clock, self._kept, self._view_budget
        records: list[tuple[int, int, int, int, bytes]] = []
        n = 0
        k_last, t_last = -1, 0  # the last tick's simulated time: a burst is mostly one tick's
        try:
            for sample in it:
                key, payload, log_time, publish_time = sample
                rc = receipts.get(key, UNSEEN)
                if rc is UNSEEN:
                    rc = receipts[key] = receipt_for(key, self._run, self._n_links)
                tick = (
                    wire_tick(payload, rc.size)  # type: ignore[union-attr]
                    if rc is not None and len(payload) <= MAX_PAYLOAD and payload.startswith(rc.head)  # type: ignore[union-attr]
                    else None
                )
                if tick is None or not payload.startswith(rc.after, tick[1]):  # type: ignore[union-attr]
                    n += self._add_records(records)  # what came before, first: the file keeps the arrival order
                    self._strict(key, payload, log_time, publish_time)
                    continue
                if sim is not None:
                    if tick[0] != k_last:
                        k_last, t_last = tick[0], sim_time(sim, tick[0])
                    log_time = t_last
                    if rc.cls is NodeLog and self._sim_now is not None and log_time < self._sim_now:  # type: ignore[union-attr]
                        log_time = self._sim_now  # module notes: Times
                    if self._sim_now is None or log_time > self._sim_now:
                        self._sim_now = log_time
                    sample = (key, payload, log_time, publish_time)
                cid = rc.cid  # type: ignore[union-attr]
                if cid is None:  # its records after those before it: the channel record goes in between
                    n += self._add_records(records)
                    cid = rc.cid = self._channel("raw", key, rc.cls)  # type: ignore[union-attr]
                seq = seqs[cid] + 1  # shared with the strict path (_add), which may write the same channel
                seqs[cid] = seq
                records.append((cid, seq & 0xFFFFFFFF, log_time, publish_time, payload))
                counts[key] += 1
                by_type[rc.name] += 1  # type: ignore[union-attr]
                if kept is not None:
                    self._kept_bytes += len(payload) + _KEPT_OVERHEAD
                    if budget is not None and self._kept_bytes > budget:
                        kept = self._kept = None  # all or none: a file with the views of a prefix would look complete
                    else:
                        kept.append(sample)
        finally:
            try:
                n += self._add_records(records)
            except OSError as exc:  # disk full: these records are lost with the one that failed, each counted
                self._fail(exc)
                self.io_errors += len(records) - 1
            self.written += n
            self._pending = self._pending or n > 0

    def _add_records(self, records: list[tuple[int, int, int, int, bytes]]) -> int:
        """The raw path's message records, written and cleared; how many."""
        n = len(records)
        if n:
            self._appender.add_many(records)
            records.clear()
        return n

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
            log_channel = self._channel("log", LOG_CHANNEL_TOPIC, None)
            self._add(log_channel, LOG_CHANNEL_TOPIC, log_time, log_json(msg, log_time), publish_time)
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
                        self._note(
                            key,
                            payload,
                            log_time,
                            publish_time,
                            str(exc) if isinstance(exc, ProtocolError) else repr(exc),
                        )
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
            why = (
                f"the raw records took more than the recorder's {self._view_budget // 2**20} MiB for them"
                if kept is None
                else "stopped by a signal"
                if done < len(kept)
                else ""
            )
            log.warning(
                "%s: %d of %d messages have no JSON view (%s); make them: %s %s",
                self.path,
                without,
                self.written,
                why,
                VIEWS_COMMAND,
                self.path,
            )
        self.add_metadata(
            "rdlmpc.views",
            {
                "made": made,
                "views": str(self.views),
                "without_view": str(without),
                "command": VIEWS_COMMAND,
                "seconds": f"{time.monotonic() - t0:.3f}",
                "cpu_seconds": f"{time.process_time() - c0:.3f}",
            },
        )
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
            "channels": self._channels.count,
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


def write_views(src: str | os.PathLike, dst: str | os.PathLike) -> McapRecorder:
    """``rdlmpc views``: a complete copy of recording ``src`` at ``dst`` with every view.

    For a file without its views (cut by SIGKILL, or past the recorder's :data:`VIEW_BUDGET`, or
    whose view pass a signal stopped): every raw record of ``src`` (all of them for a complete
    file; every complete chunk's for a truncated one), byte for byte with its times, each strictly
    decoded with its views, the rejected ones noted; the metadata of ``src`` but the recorder's
    counters, which are the copy's; nothing of a damaged chunk (protocol/mcapcheck.py: the source's verdict is the
    recorder's ``source_integrity``). Returns the closed recorder (its counters); raises
    ProtocolError for a file that is not MCAP and OSError for one it cannot read or write.
    """
    log, records = raw_records(src)
    meta = {name: md for name, md in log.metadata.items() if name not in ("rdlmpc.recorder", "rdlmpc.views")}
    run = log.metadata.get("rdlmpc.config", {}).get("run")
    n_agents = log.metadata.get("rdlmpc.model", {}).get("n_agents", "")
    rec = McapRecorder(
        dst,
        metadata=meta,
        run=run,
        n_links=int(n_agents) if n_agents.isdigit() else None,
        flush_interval=None,
        fsync=False,
        views="live",
    )
    with rec:
        for key, log_time, publish_time, payload in records:
            rec.write(key, payload, log_time, publish_time)
        rec.add_metadata(
            "rdlmpc.views.source",
            {
                "path": os.fspath(src),
                "truncated": str(log.truncated).lower(),
                "lost_bytes": str(log.lost_bytes),
                "integrity": log.integrity.status,
            },
        )
    rec.source_integrity = log.integrity
    return rec
