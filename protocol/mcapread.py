"""Reading an rdlmpc recording (MCAP), complete or cut short by a killed recorder (no zenoh).

The file's layout is :mod:`~rdlmpc.protocol.mcaplog`'s; :func:`read_run` decodes its raw records,
:func:`raw_records` gives them as they are (``rdlmpc views`` copies them), :func:`recorded_count`
reads a finished file's summary only.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Metadata
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding

from .messages import Message, ProtocolError, decode_any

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
        log.rejected.append((channel.topic, log_time, bytes(data)))
        return
    log.messages.append((channel.topic, log_time, msg))


def _last_complete_record(data: bytes) -> tuple[int, bool]:
    """End offset of the last complete top-level record, and whether a footer was seen."""
    pos = len(MAGIC)
    n = len(data)
    while pos + 9 <= n:
        opcode = data[pos]
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        end = pos + 9 + length
        if end > n:
            break
        pos = end
        if opcode == Opcode.FOOTER:  # the closing magic follows
            return pos, pos + len(MAGIC) <= n and data[pos : pos + 8] == MAGIC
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
        head = f.read(len(MAGIC))
        if len(head) < len(MAGIC):
            if MAGIC.startswith(head):  # killed before the header was written
                log.truncated = True
                log.lost_bytes = len(head)
                return
        if head != MAGIC:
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
