"""The schemas and channels of a recording, each registered with mcap's Writer on first use.

:class:`Channels` keeps them for :class:`~rdlmpc.protocol.mcaplog.McapRecorder` (the module notes of
:mod:`~rdlmpc.protocol.mcaplog` give the layout: per message type a raw and a view schema, per key a
raw channel, its view channel, ``/log``, the invalid channels and ``/rejected``). No zenoh.
"""

from __future__ import annotations

import json

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from .mcapview import LOG_SCHEMA, LOG_SCHEMA_NAME, UNITS_KEY
from .wire import Message

__all__ = ["Channels"]


class Channels:
    """The channel ids of one recording, by kind (``raw``, ``view``, ``log``, ``invalid``, ``note``) and
    topic; ``units`` the view channels' units (by view topic), from the recorded config."""

    def __init__(self, writer: Writer, units: dict[str, str]) -> None:
        self._writer, self._units = writer, units
        self._schemas: dict[type, tuple[int, int]] = {}
        self._channels: dict[tuple[str, str], int] = {}  # (kind, topic) -> id

    @property
    def count(self) -> int:
        """Channels registered so far."""
        return len(self._channels)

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

    def channel(self, kind: str, topic: str, cls: type[Message] | None, of: str = "") -> int:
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
                topic,
                MessageEncoding.JSON,
                self._schema_ids(cls)[1],
                {"view_of": of, **({UNITS_KEY: self._units[topic]} if topic in self._units else {})},
            )
        elif kind == "log":
            schema = self._writer.register_schema(
                LOG_SCHEMA_NAME, SchemaEncoding.JSONSchema, json.dumps(LOG_SCHEMA).encode()
            )
            cid = self._writer.register_channel(topic, MessageEncoding.JSON, schema, {})
        elif kind == "invalid":
            cid = self._writer.register_channel(topic, MessageEncoding.MessagePack, 0, {"valid": "false"})
        else:  # "note"
            cid = self._writer.register_channel(topic, MessageEncoding.JSON, 0, {})
        self._channels[(kind, topic)] = cid
        return cid
