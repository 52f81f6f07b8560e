"""Reading an rdlmpc recording (MCAP), complete or cut short by a killed recorder (no zenoh).

The file's layout is :mod:`~rdlmpc.protocol.mcaplog`'s; :func:`read_run` decodes its raw records,
:func:`raw_records` gives them as they are (``rdlmpc views`` copies them), :func:`recorded_count`
reads a finished file's summary only.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Metadata
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding

from .fields import ProtocolError
from .legacy import LegacyJoin, legacy_certificate
from .mcapcheck import INTACT, TRUNCATED, Integrity, check
from .messages import Control, decode_any
from .wire import Message

__all__ = ["RunLog", "read_run", "raw_records", "recorded_count", "MAGIC"]

#: The first bytes of every MCAP file.
MAGIC = b"\x89MCAP0\r\n"


@dataclass
class RunLog:
    """Everything recovered from one recording.

    Attributes
    ----------
    metadata : dict[str, dict[str, str]]
    messages : list of (key, received_ns, Message)
        Valid samples in file order, decoded with the current definitions, with the
        receive time (the record's ``publish_time``: when the run's router had it).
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
    integrity : Integrity
        Whether the file is intact, truncated or damaged, and each damaged part
        (:mod:`~rdlmpc.protocol.mcapcheck`); nothing of a damaged chunk is in
        ``messages``.
    """

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: list[tuple[str, int, Message]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False
    lost_bytes: int = 0
    undecodable: int = 0
    rejected: list[tuple[str, int, bytes]] = field(default_factory=list)
    integrity: Integrity = field(default_factory=Integrity)
    #: an old recording's certificates (versions 2, 3) as today's messages (:mod:`~rdlmpc.protocol.legacy`)
    legacy: LegacyJoin = field(default_factory=LegacyJoin, repr=False)

    def of_type(self, cls: type[Message]) -> list[tuple[str, int, Message]]:
        """The messages of one type."""
        return [m for m in self.messages if type(m[2]) is cls]


def _is_raw(channel: Channel) -> bool:
    """A raw channel: the payload bytes as received (msgpack), on the Zenoh key itself (views' topics start with /)."""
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
        try:
            old = legacy_certificate(bytes(data))
        except ProtocolError:
            old = None
        if old is None:
            log.rejected.append((channel.topic, log_time, bytes(data)))
            return
        msg = log.legacy.add(old)
        if msg is None:
            return
    log.messages.append((channel.topic, log_time, msg))


def _join_legacy(log: RunLog) -> None:
    """An old recording's Controls with their ticks' certificate parts (:class:`~rdlmpc.protocol.legacy.LegacyJoin`)."""
    if log.legacy:
        log.messages = [(key, t, log.legacy.control(m) if type(m) is Control else m) for key, t, m in log.messages]


def _read_records(integ: Integrity, log: RunLog, sink: Callable[[Channel, Any], None]) -> None:
    """The intact records :func:`~rdlmpc.protocol.mcapcheck.check` found, in file order: a truncated or
    damaged file, read without its index; the damaged chunks are not among them."""
    channels: dict[int, Channel] = {}
    for _pos, record in integ.records:
        for r in breakup_chunk(record) if isinstance(record, Chunk) else [record]:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, McapMessage):
                ch = channels.get(r.channel_id)
                if ch is not None:
                    sink(ch, r)
            elif isinstance(r, Metadata):
                log.metadata[r.name] = dict(r.metadata)


def _name_ticks(log: RunLog, clock: list[tuple[int, int]]) -> None:
    """The ticks each damaged chunk's log times fall on, interpolated between ``(log_time, k)`` of the messages
    read (exact on the lockstep clock, where a tick's log time is its simulated time; the receive clock's
    neighbourhood in real time): a chunk may have held whole ticks, of which no intact message is left."""
    if not clock:
        return
    clock.sort()
    times, ks = np.array([t for t, _ in clock], dtype=float), np.array([k for _, k in clock], dtype=float)
    for d in log.integrity.damage:
        if d.log_times is not None:
            lo, hi = (int(round(float(np.interp(t, times, ks)))) for t in d.log_times)
            d.ticks = (lo, hi)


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
    clock: list[tuple[int, int]] = []

    def sink(channel: Channel, message: Any) -> None:
        before = len(log.messages)
        _collect(log, channel, message.publish_time, message.data)
        if log.integrity.damage and len(log.messages) > before:  # the log clock, to name a damaged chunk's ticks
            k = getattr(log.messages[-1][2], "k", None)
            if isinstance(k, int) and k >= 0:
                clock.append((message.log_time, k))

    _read(path, log, sink)
    _join_legacy(log)
    _name_ticks(log, clock)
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
        data = f.read()
    if len(data) < len(MAGIC) and MAGIC.startswith(data):  # killed before the header was written
        log.truncated, log.lost_bytes = True, len(data)
        log.integrity = Integrity(status=TRUNCATED, lost_bytes=len(data))
        return
    if data[: len(MAGIC)] != MAGIC:
        raise ProtocolError("mcap", f"not an MCAP file: {os.fspath(path)!r}")
    log.integrity = integ = check(data)
    log.truncated, log.lost_bytes = integ.status == TRUNCATED, integ.lost_bytes
    if integ.status != INTACT or not integ.summary_ok:
        _read_records(integ, log, sink)
        return
    seen: list[tuple[Channel, Any]] = []
    try:
        reader = make_reader(io.BytesIO(data), validate_crcs=True)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            seen.append((channel, message))
        metadata = {md.name: dict(md.metadata) for md in reader.iter_metadata()}
    except Exception:  # noqa: BLE001 - an index the indexed reader cannot use: the checked records in file order
        _read_records(integ, log, sink)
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
