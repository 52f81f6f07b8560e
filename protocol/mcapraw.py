"""The recorder's raw path: the check at receipt and the message records, no decode.

:class:`Receipt` holds what every valid payload on one key begins with; :class:`Appender` writes a
message record into mcap's open chunk with one ``struct.pack``. :mod:`~rdlmpc.protocol.mcaplog`
(module notes: Views) uses both; no zenoh.
"""

from __future__ import annotations

import array
import io
import struct
import sys
from collections.abc import Iterable

import msgpack
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex, Statistics
from mcap.writer import Writer

from .fields import ProtocolError
from .keys import key_node, message_type_for_key, parse_key
from .wire import Message

__all__ = ["Appender", "Receipt", "receipt_for", "UNSEEN"]

UNSEEN = object()  # a key not looked at yet (None: a key without a receipt check)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9  # a message record's length without its data
_MESSAGE = int(Opcode.MESSAGE)  # the opcode as a plain int: an enum member costs a lookup per record
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' length
_SWAP = sys.byteorder != "little"  # an array's bytes are the machine's; MCAP's are little-endian


class _Index(MessageIndex):
    """A chunk's message index of one channel, its entries' numbers in one flat array (:class:`Appender`
    adds them) and written in one piece (``MessageIndex.write`` writes each entry's two numbers by two
    calls); the same bytes. ``records`` stays empty: in a Writer the Appender knows, every message
    record is the Appender's."""

    def __init__(self, channel_id: int) -> None:
        super().__init__(channel_id=channel_id, records=[])
        self.flat = array.array("Q")  #: log time, offset, log time, offset, ...

    def write(self, stream: RecordBuilder) -> None:
        flat = self.flat
        if self.records:  # pragma: no cover - not from an Appender (see the class notes)
            flat = flat + array.array("Q", [v for entry in self.records for v in entry])
        if _SWAP:
            flat = array.array("Q", flat)
            flat.byteswap()
        size = 8 * len(flat)
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + size, self.channel_id, size) + flat.tobytes())


class Appender:
    """Message records into mcap's Writer's open chunk, without its per-message Python.

    ``Writer.add_message`` builds a record object and writes it field by field (a large share of
    the raw path's time, docs/performance.md); this packs each record's head with one
    ``struct.pack``, writes a burst's records into the chunk in one piece and updates the same
    statistics and message index, so the file is byte for byte what ``add_message`` writes
    (``tests/test_mcaplog.py`` compares them). It reaches into the Writer's private state
    (name-mangled attributes of mcap 1.x): :attr:`ok` is False when they are not what it expects
    (another mcap), and it then calls ``add_message`` for each record.
    """

    def __init__(self, writer: Writer, chunk_size: int) -> None:
        self._writer, self._chunk_size = writer, chunk_size
        self._stats = getattr(writer, "_Writer__statistics", None)
        self._chunks = getattr(writer, "_Writer__chunk_builder", None)
        rb = getattr(self._chunks, "record_writer", None)
        self.ok = (
            isinstance(self._stats, Statistics)
            and type(self._chunks) is ChunkBuilder
            and type(rb) is RecordBuilder
            and isinstance(getattr(rb, "_buffer", None), io.BytesIO)
        )

    def add(self, cid: int, seq: int, log_time: int, publish_time: int, data: bytes) -> None:
        """One message record (the strict path's, one at a time)."""
        self.add_many(((cid, seq, log_time, publish_time, data),))

    def add_many(self, records: Iterable[tuple[int, int, int, int, bytes]]) -> None:
        """Message records ``(channel id, sequence, log time, publish time, data)`` in order: the bytes,
        statistics and message index ``Writer.add_message`` gives each, with the per-record counters kept
        in locals and stored once per chunk (a chunk that fills up is closed as mcap closes it)."""
        if not self.ok:  # an mcap whose Writer is not the one the Appender knows: its own add_message
            for cid, seq, log_time, publish_time, data in records:
                self._writer.add_message(
                    channel_id=cid, log_time=log_time, data=data, publish_time=publish_time, sequence=seq
                )
            return
        st, cb = self._stats, self._chunks
        assert st is not None and cb is not None
        pack, indices, per_channel = _MESSAGE_HEAD.pack, cb.message_indices, st.channel_message_counts
        parts: list[bytes] = []  # this chunk's new records' bytes, written in one piece
        pos = cb.record_writer._buffer.tell()  # where the next record starts in the chunk
        n, lo, hi = 0, 0, 0  # this chunk's new records and their log times' range
        try:
            for cid, seq, log_time, publish_time, data in records:
                head = pack(_MESSAGE, _MESSAGE_FIXED + len(data), cid, seq, log_time, publish_time)
                index = indices.get(cid)
                if index is None:
                    index = indices[cid] = _Index(cid)
                index.flat.extend((log_time, pos))
                parts += (head, data)
                pos += _MESSAGE_HEAD.size + len(data)
                per_channel[cid] += 1
                if n == 0 or log_time < lo:
                    lo = log_time
                if n == 0 or log_time > hi:
                    hi = log_time
                n += 1
                if pos > self._chunk_size:  # Writer.__maybe_finalize_chunk
                    self._put(parts, n, lo, hi)
                    n = 0
                    self._writer.flush()
                    pos = cb.record_writer._buffer.tell()
        finally:
            self._put(parts, n, lo, hi)

    def _put(self, parts: list[bytes], n: int, lo: int, hi: int) -> None:
        """The records ``parts`` into the chunk, and their ``n`` log times ``lo..hi`` into its statistics."""
        if n:
            assert self._chunks is not None
            self._chunks.record_writer._buffer.write(b"".join(parts))
            parts.clear()
            self._count(n, lo, hi)

    def _count(self, n: int, lo: int, hi: int) -> None:
        """``n`` records of log times ``lo..hi`` into Writer.add_message's statistics and the chunk's."""
        st, cb = self._stats, self._chunks
        assert st is not None and cb is not None
        if st.message_count == 0 or lo < st.message_start_time:
            st.message_start_time = lo
        if hi > st.message_end_time:
            st.message_end_time = hi
        st.message_count += n
        if cb.num_messages == 0 or lo < cb.message_start_time:
            cb.message_start_time = lo
        if hi > cb.message_end_time:
            cb.message_end_time = hi
        cb.num_messages += n


class Receipt:
    """What every valid payload on one key begins with (:meth:`Message.wire_head`), and the bytes
    after its tick (the link or node its key names), for the check at receipt; with what the raw path
    writes for the key once one passes (its type's name, its raw channel), so that a payload costs one
    lookup."""

    __slots__ = ("cls", "head", "after", "size", "name", "cid")

    def __init__(self, cls: type[Message], head: bytes, after: bytes) -> None:
        self.cls, self.head, self.after = cls, head, after
        self.size, self.name = len(head), cls.__name__
        self.cid: int | None = None  #: the key's raw channel, registered with its first valid payload


def receipt_for(key: str, run: str | None, n_links: int | None) -> Receipt | None:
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
    return Receipt(cls, cls.wire_head(info.run), after)
