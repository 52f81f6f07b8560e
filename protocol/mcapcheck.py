"""Is a recording intact? Every MCAP CRC of an rdlmpc recording checked, and each damaged part named.

An MCAP file carries three kinds of CRC: each chunk's (of its uncompressed records), the data
section's (every byte before the ``DataEnd`` record; rdlmpc writes it since the recorder turned
``enable_data_crcs`` on, 0 in older files, then unchecked) and the summary's (the summary section,
its offsets and the footer's fields). The mcap package checks the first two when asked
(``validate_crc`` of :func:`mcap.stream_reader.get_chunk_data_stream`, the stream reader's
``validate_crcs``); the summary's it does not check, so :func:`check` computes it with ``zlib``.

:func:`check` walks the file's top-level records one by one and gives an :class:`Integrity`:

- ``intact``: every record frames, every CRC matches, the footer and closing magic are there;
- ``truncated``: what is there is intact but the file ends early (a recorder killed mid-write);
- ``damaged``: a record whose CRC does not match or that does not parse, each one a :class:`Damage`
  naming its offset and, for a chunk, the topics and log times it held (its message indexes; the
  reader turns the log times into ticks). Damage wins over truncation.

The reader (:mod:`~rdlmpc.protocol.mcapread`) then skips the damaged chunks: nothing in them is
trusted, and what they held is "lost in the file", never network loss. After a record whose framing
is broken (its length or opcode flipped) the walk resumes at the next chunk the summary's chunk
index names, or failing that at the next offset where a chunk parses and its CRC matches.
"""

from __future__ import annotations

import io
import re
import zlib
from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

__all__ = ["INTACT", "TRUNCATED", "DAMAGED", "Damage", "DamagedRecording", "Integrity", "check", "EXIT_CODES"]

INTACT, TRUNCATED, DAMAGED = "intact", "truncated", "damaged"
#: ``rdlmpc replay``'s exit code for a file that is not intact (above the control-failure codes 4-6, so
#: "the largest when several" still holds); an intact file leaves the exit code to the control verdict.
EXIT_CODES = {INTACT: 0, TRUNCATED: 7, DAMAGED: 8}

_MAGIC = b"\x89MCAP0\r\n"
_HEAD = 9  # opcode (1) and length (8) of every record
_FOOTER_LEN = 8 + 8 + 4  # summary start, summary offset start, summary CRC
_KNOWN = frozenset(int(op) for op in Opcode)
_SKIPPED = object()  # a record framed but not parsed
#: topics whose messages carry the tick they are for (raw keys and their views): a link's or the plant's
_TICKED = re.compile(r"(^|/)(link/\d+|plant|central)/")


@dataclass
class Damage:
    """One damaged part of a recording."""

    offset: int  #: byte offset of the damaged record (or of the first byte that could not be framed)
    what: str  #: ``chunk``, ``record``, ``data section``, ``summary``, ``footer``
    detail: str  #: why, in a few words (which CRC, what failed to parse)
    #: messages per topic the record held, from its message indexes (empty: unknown)
    topics: dict[str, int] = field(default_factory=dict)
    log_times: tuple[int, int] | None = None  #: (first, last) log time of its messages [ns], if known
    ticks: tuple[int, int] | None = None  #: the ticks those log times fall on (set by the reader)
    length: int = 0  #: bytes skipped

    def line(self) -> str:
        """One line: where, what, which ticks and topics."""
        parts = [f"{self.what} at offset {self.offset} ({self.length} bytes): {self.detail}"]
        if self.ticks is not None:
            parts.append(
                f"ticks {self.ticks[0]}..{self.ticks[1]}" if self.ticks[0] != self.ticks[1] else f"tick {self.ticks[0]}"
            )
        if self.topics:
            parts.append(
                f"{sum(self.topics.values())} messages on "
                + ", ".join(f"{t} {n}" for t, n in sorted(self.topics.items(), key=lambda kv: -kv[1])[:4])
                + (" ..." if len(self.topics) > 4 else "")
            )
        return "; ".join(parts)


@dataclass
class Integrity:
    """What :func:`check` found."""

    status: str = INTACT  #: :data:`INTACT`, :data:`TRUNCATED` or :data:`DAMAGED`
    damage: list[Damage] = field(default_factory=list)
    lost_bytes: int = 0  #: after the last complete record of a truncated file
    #: offsets of the damaged chunks, which the reader skips
    bad_chunks: set[int] = field(default_factory=set)
    #: every intact top-level record in file order, as ``(offset, record)`` (chunks unbroken), message indexes
    #: aside
    records: list[tuple[int, Any]] = field(default_factory=list)
    summary_ok: bool = False  #: a summary is there and its CRC matches (the indexed reader may use it)
    data_crc_checked: bool = False  #: the file carries a data-section CRC (written since the check exists)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status]

    def lost_in_file(self) -> Counter:
        """Messages per topic that the damaged chunks held (as far as their message indexes say)."""
        out: Counter = Counter()
        for d in self.damage:
            out.update(d.topics)
        return out


class DamagedRecording(ValueError):
    """A recording whose CRCs do not match, read where only an intact one will do (``load``): the first damaged
    part in the message, every one in ``integrity``."""

    def __init__(self, path: str, integrity: Integrity) -> None:
        self.integrity = integrity
        more = len(integrity.damage) - 1
        super().__init__(
            f"{path}: the recording is damaged: {integrity.damage[0].line()}"
            + (f" (and {more} more)" if more > 0 else "")
            + "; allow_damaged=True reads the rest"
        )


def _parse(data: bytes, pos: int, length: int) -> Any:
    """The record at ``pos`` (``length`` its body's), parsed by mcap's own reader; None for an opcode
    the reader skips."""
    stream = StreamReader(io.BytesIO(data[pos : pos + _HEAD + length]), skip_magic=True, emit_chunks=True)
    return next(iter(stream.records), None)


def _closed_footer(data: bytes) -> tuple[int, Footer] | None:
    """The footer of a file that ends with one and the closing magic, and its offset."""
    at = len(data) - len(_MAGIC) - _HEAD - _FOOTER_LEN
    if at < len(_MAGIC) or data[-len(_MAGIC) :] != _MAGIC or data[at] != Opcode.FOOTER:
        return None
    if int.from_bytes(data[at + 1 : at + _HEAD], "little") != _FOOTER_LEN:
        return None
    try:
        footer = _parse(data, at, _FOOTER_LEN)
    except Exception:  # noqa: BLE001 - a damaged footer: the file is not taken as closed
        return None
    return (at, footer) if isinstance(footer, Footer) else None


def _summary(data: bytes, integ: Integrity) -> tuple[int | None, int]:
    """Check the summary's CRC: the summary's start if it is intact (None: no summary, or a damaged one), and
    the footer's offset."""
    closed = _closed_footer(data)
    if closed is None:
        return None, len(data)
    at, footer = closed
    start = footer.summary_start or at
    if not len(_MAGIC) <= start <= at:
        integ.damage.append(Damage(at, "footer", f"summary start {start} outside the file", length=_HEAD + _FOOTER_LEN))
        return None, at
    if footer.summary_crc:
        crc = zlib.crc32(data[start : at + _HEAD + 16])  # the summary, its offsets and the footer up to its CRC
        if crc != footer.summary_crc:
            integ.damage.append(
                Damage(
                    start,
                    "summary",
                    f"summary CRC {crc:#010x} != recorded {footer.summary_crc:#010x} (the summary or the footer)",
                    length=at + _HEAD + _FOOTER_LEN - start,
                )
            )
            return None, at  # nothing of it trusted, its start included: the walk reads on to the footer
    integ.summary_ok = True
    return start, at


def _index(data: bytes, start: int, at: int) -> tuple[list[int], dict[int, Channel]]:
    """An intact summary's chunk offsets and channels (read only once something is damaged)."""
    chunks: list[int] = []
    channels: dict[int, Channel] = {}
    pos = start
    while pos < at:
        length = int.from_bytes(data[pos + 1 : pos + _HEAD], "little")
        rec = _parse(data, pos, length)
        if isinstance(rec, ChunkIndex):
            chunks.append(rec.chunk_start_offset)
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        pos += _HEAD + length
    return sorted(chunks), channels


def _chunk_ok(data: bytes, pos: int) -> bool:
    """Whether a chunk record starts at ``pos`` and its CRC matches (for finding the way after damage)."""
    if data[pos] != Opcode.CHUNK or pos + _HEAD > len(data):
        return False
    length = int.from_bytes(data[pos + 1 : pos + _HEAD], "little")
    if pos + _HEAD + length > len(data):
        return False
    try:
        chunk = _parse(data, pos, length)
        if not isinstance(chunk, Chunk) or not chunk.uncompressed_crc:
            return False
        breakup_chunk(chunk, validate_crc=True)
    except Exception:  # noqa: BLE001 - not a chunk here
        return False
    return True


def _resume(data: bytes, after: int, end: int, chunks: list[int]) -> int | None:
    """Where the walk goes on after a record that cannot be framed: the next indexed chunk, else the next
    offset holding a chunk whose CRC matches, else the data section's end (None: nothing more)."""
    for c in chunks:
        if c >= after:
            return c
    pos = data.find(bytes([Opcode.CHUNK]), after, end)
    while pos >= 0:
        if _chunk_ok(data, pos):
            return pos
        pos = data.find(bytes([Opcode.CHUNK]), pos + 1, end)
    return None


def check(data: bytes) -> Integrity:
    """The integrity of the recording ``data`` (starting with the MCAP magic; the caller checks that)."""
    integ = Integrity()
    summary_start, footer_at = _summary(data, integ)
    walk = _Walk(data, integ, summary_start, footer_at)
    walk.run()
    if integ.damage:
        integ.status = DAMAGED
    elif summary_start is None and not walk.closed:
        integ.status = TRUNCATED
    return integ


class _Walk:
    """:func:`check`'s walk over the top-level records of the data section (the whole file without a summary)."""

    def __init__(self, data: bytes, integ: Integrity, summary_start: int | None, footer_at: int) -> None:
        self.data, self.integ, self.summary, self.footer_at = data, integ, summary_start, footer_at
        self.end = summary_start if summary_start is not None else len(data)
        # a file that ends with the closing magic was closed: a record that runs past its end is damage, not a cut
        self.closed = len(data) >= 2 * len(_MAGIC) and data.endswith(_MAGIC)
        self.pending: Counter | None = None  # message counts per channel of the damaged chunk just read
        self.damaged: list[tuple[Damage, Counter]] = []
        self.times: dict[int, list[tuple[int, list[int]]]] = {}  # a damaged chunk's log times per channel

    def run(self) -> None:
        data, end, pos = self.data, self.end, len(_MAGIC)
        while pos < end:
            op = data[pos]
            length = int.from_bytes(data[pos + 1 : pos + _HEAD], "little")
            if not self.closed and (pos + _HEAD > end or (op in _KNOWN and pos + _HEAD + length > end)):
                self.integ.lost_bytes = len(data) - pos  # a record the writer did not finish: truncation
                break
            rec, why = self._frame(pos, op, length)
            if rec is None:
                nxt = _resume(data, pos + 1, end, self.indexed[0])
                self.integ.damage.append(
                    Damage(
                        pos,
                        "record",
                        why + (", the rest of the data section unreadable" if nxt is None else ""),
                        length=(end if nxt is None else nxt) - pos,
                    )
                )
                self.pending = None
                if nxt is None:
                    break
                pos = nxt
                continue
            if rec is _SKIPPED:
                pass
            elif isinstance(rec, Chunk):
                self._chunk(pos, rec, length)
            elif isinstance(rec, MessageIndex):
                if self.pending is not None:
                    self.pending[rec.channel_id] += len(rec.records)
                    self.times.setdefault(id(self.pending), []).append((rec.channel_id, [t for t, _ in rec.records]))
            elif self._other(pos, rec, length):
                break
            pos += _HEAD + length
        for d, by_channel in self.damaged:
            d.topics = {self._topic(c): n for c, n in by_channel.items()}
            # the ticks are the data's (links, plant), not the node events' and heartbeats' (start-up ticks)
            data_times = [
                t for c, ts in self.times.get(id(by_channel), []) if _TICKED.search(self._topic(c)) for t in ts
            ]
            if data_times:
                d.log_times = (min(data_times), max(data_times))

    def _topic(self, channel: int) -> str:
        channels = self.channels
        return channels[channel].topic if channel in channels else f"channel {channel}"

    @cached_property
    def indexed(self) -> tuple[list[int], dict[int, Channel]]:
        """The intact summary's chunk offsets and channels (none without one)."""
        return _index(self.data, self.summary, self.footer_at) if self.summary is not None else ([], {})

    @cached_property
    def channels(self) -> dict[int, Channel]:
        """Every channel the file defines where it is intact: the summary's, the intact chunks' and the top
        level's (read only to name what a damaged chunk held)."""
        out = dict(self.indexed[1])
        for _pos, rec in self.integ.records:
            for r in breakup_chunk(rec) if isinstance(rec, Chunk) else [rec]:
                if isinstance(r, Channel):
                    out[r.id] = r
        return out

    def _frame(self, pos: int, op: int, length: int) -> tuple[Any, str]:
        """The record at ``pos``, or None and why it cannot be read; a message index only after a damaged
        chunk (what it held), else framed and skipped (the data section's CRC covers it)."""
        if op == Opcode.MESSAGE_INDEX and self.pending is None and pos + _HEAD + length <= self.end:
            return _SKIPPED, ""
        if op not in _KNOWN:
            return None, f"no record starts here (opcode {op:#04x})"
        if pos + _HEAD + length > self.end:
            return None, f"record length {length} runs past the data section"
        try:
            rec = _parse(self.data, pos, length)
        except Exception as exc:  # noqa: BLE001 - a record mcap cannot parse
            return None, f"{Opcode(op).name.lower()} record does not parse ({type(exc).__name__})"
        return rec, "" if rec is not None else f"opcode {op:#04x} unreadable"

    def _chunk(self, pos: int, rec: Chunk, length: int) -> None:
        """A chunk: kept if its CRC matches, else a :class:`Damage` that its message indexes describe."""
        self.pending = None
        try:
            get_chunk_data_stream(rec, validate_crc=True)  # decompressed and its CRC checked; parsed by the reader
        except Exception as exc:  # noqa: BLE001 - CRCValidationError, or a chunk that does not decompress
            d = Damage(
                pos,
                "chunk",
                "chunk CRC does not match"
                if "crc" in str(exc).lower()
                else f"chunk does not decompress ({type(exc).__name__})",
                log_times=(rec.message_start_time, rec.message_end_time),
                length=_HEAD + length,
            )
            self.integ.damage.append(d)
            self.integ.bad_chunks.add(pos)
            self.pending = Counter()
            self.damaged.append((d, self.pending))
            return
        self.integ.records.append((pos, rec))

    def _other(self, pos: int, rec: Any, length: int) -> bool:
        """Any other record: the data section's CRC at its end, the closing magic after a footer; True: stop."""
        self.pending = None
        data, integ = self.data, self.integ
        if isinstance(rec, DataEnd) and rec.data_section_crc:
            integ.data_crc_checked = True
            crc = zlib.crc32(data[:pos])
            if crc != rec.data_section_crc and not any(d.what in ("chunk", "record") for d in integ.damage):
                integ.damage.append(
                    Damage(
                        len(_MAGIC),
                        "data section",
                        f"data CRC {crc:#010x} != recorded {rec.data_section_crc:#010x} "
                        "with every chunk intact: a record outside the chunks (header, schema, channel, metadata, "
                        "message index) is damaged",
                        length=pos - len(_MAGIC),
                    )
                )
        elif isinstance(rec, Footer):  # reached by the walk: the summary's CRC failed or the file is not closed
            after = data[pos + _HEAD + length :]
            if not _MAGIC.startswith(after):  # a prefix of it is a cut, not damage
                integ.damage.append(Damage(pos + _HEAD + length, "footer", "closing magic damaged", length=len(after)))
            return True
        integ.records.append((pos, rec))
        return False
