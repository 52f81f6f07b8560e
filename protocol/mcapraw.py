"""The recorder's raw path: the check at receipt and the message records, no decode.

:class:`Receipt` holds what every valid payload on one key begins with; :class:`Appender` writes a
message record into mcap's open chunk with one ``struct.pack``. :mod:`~rdlmpc.protocol.mcaplog`
(module notes: Views) uses both; no zenoh.
"""

from __future__ import annotations

import io
import struct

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


class _Index(MessageIndex):
    """A chunk's message index of one channel, written in one ``struct.pack`` (``MessageIndex.write``
    writes each entry's two numbers by two calls: a fifth of the raw path's cost); the same bytes."""

    def write(self, stream: RecordBuilder) -> None:
        flat = [v for entry in self.records for v in entry]
        stream.write(
            struct.pack(
                f"<BQHI{len(flat)}Q", Opcode.MESSAGE_INDEX, 6 + 8 * len(flat), self.channel_id, 8 * len(flat), *flat
            )
        )


class Appender:
    """Message records into mcap's Writer's open chunk, without its per-message Python.

    ``Writer.add_message`` builds a record object and writes it field by field (a large share of
    the raw path's time, docs/performance.md); this writes the same bytes in one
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
        self.ok = (
            isinstance(self._stats, Statistics)
            and type(self._chunks) is ChunkBuilder
            and type(rb) is RecordBuilder
            and isinstance(getattr(rb, "_buffer", None), io.BytesIO)
        )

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
            index = cb.message_indices[cid] = _Index(channel_id=cid, records=[])
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), cid, seq, log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:  # Writer.__maybe_finalize_chunk
            self._writer.flush()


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
