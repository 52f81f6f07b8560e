"""The base of every wire message: construction-time validation, msgpack encoding, strict
decoding, the JSON view and the JSON Schema, all driven by the field specs
(:mod:`rdlmpc.protocol.fields`). The message types are in :mod:`rdlmpc.protocol.messages`.
Decoding and encoding go through the compiled codec (:mod:`rdlmpc.protocol.codec`, msgspec Structs made
from the same specs); what it does not accept outright is decoded here, by the specs, which give the reason.
A node's own messages are built and mapped for the wire by code generated from the specs once per type
(:mod:`rdlmpc.protocol.builders`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Mapping, Self

import msgpack
import numpy as np

from . import codec
from .builders import builder, wire_map
from .codec import fast_decode
from .fields import (
    JSON_SCHEMA_DIALECT,
    ArraySpec,
    IntSpec,
    Layout,
    ListSpec,
    ProtocolError,
    Spec,
    StrSpec,
    Untrusted,
    bind_parsed,
    is_int,
    is_seq,
    parse_dim,
    spec_field,
    type_name,
)

#: Combinations of shapes whose dimension symbols :meth:`Message.trusted` keeps bound, per message type
#: (a node sends a handful; plug and play changes a few; more are bound again).
SHAPES_KEPT = 64

# --------------------------------------------------------------------------
# Base class
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Message:
    """Base of every rdlmpc message: the run id and the tick.

    Construction validates and normalises every field (arrays become read-only
    float64 copies, lists become tuples); an invalid value raises
    ProtocolError. Equality is bit-exact (NaN equals NaN, ``-0.0 != 0.0``).
    """

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    TOPIC: ClassVar[str] = ""
    #: minimum value of each dimension symbol
    DIM_MIN: ClassVar[Mapping[str, int]] = {}
    #: The older versions this type still decodes (old recordings replay): version -> a function from
    #: that version's payload to this version's, which raises ProtocolError on what it cannot convert.
    #: The one place a version is upgraded; the result is then checked like any payload.
    UPGRADES: ClassVar[Mapping[int, Callable[[dict], dict]]] = {}

    run: str = spec_field(StrSpec(name=True), "run id")
    k: int = spec_field(IntSpec(minimum=0), "tick")

    # -- validation -------------------------------------------------------

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # "schema" and "v" are the envelope keys of the wire map
        for reserved in ("schema", "v"):
            if reserved in cls.__dict__.get("__annotations__", {}):
                raise TypeError(f"{cls.__name__}: field name {reserved!r} is reserved")

    @classmethod
    def _name(cls) -> str:
        return cls.__name__

    @classmethod
    def _specs(cls) -> tuple[tuple[str, Spec], ...]:
        cached = cls.__dict__.get("_SPECS_CACHE")
        if cached is None:
            cached = tuple((f.name, f.metadata["spec"]) for f in dataclasses.fields(cls))
            setattr(cls, "_SPECS_CACHE", cached)
        return cached

    @classmethod
    def _layout(cls) -> Layout:
        cached = cls.__dict__.get("_LAYOUT_CACHE")
        if cached is None:
            name = cls._name()
            specs = cls._specs()

            def identity(method: str, spec: Spec) -> bool:
                return getattr(type(spec), method) is getattr(Spec, method)

            links = []
            for fname, spec in specs:
                if isinstance(spec, IntSpec) and spec.link:
                    links.append((fname, f"{name}.{fname}", False, _spec_min(spec) == -1))
                elif isinstance(spec, ListSpec) and isinstance(spec.item, IntSpec) and spec.item.link:
                    links.append((fname, f"{name}.{fname}", True, _spec_min(spec) == -1))
            cached = Layout(
                coerce=tuple(
                    (fname, f"{name}.{fname}", spec.coerce, isinstance(spec, ArraySpec)) for fname, spec in specs
                ),
                wire=tuple((fname, None if identity("to_wire", spec) else spec.to_wire) for fname, spec in specs),
                json=tuple(
                    (fname, None if identity("to_json", spec) and identity("to_wire", spec) else spec.to_json)
                    for fname, spec in specs
                ),
                keys=frozenset(("schema", "v", *(fname for fname, _ in specs))),
                links=tuple(links),
                arrays=tuple(fname for fname, spec in specs if isinstance(spec, ArraySpec)),
                lists=tuple(fname for fname, spec in specs if isinstance(spec, ListSpec) and spec.length),
                bind_arrays=tuple(
                    (fname, tuple(parse_dim(d) for d in spec.shape))
                    for fname, spec in specs
                    if isinstance(spec, ArraySpec)
                ),
                bind_lists=tuple(
                    (fname, spec.length) for fname, spec in specs if isinstance(spec, ListSpec) and spec.length
                ),
            )
            setattr(cls, "_LAYOUT_CACHE", cached)
        return cached

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        deferred = []
        # Frozen: store the coerced values straight into the instance dict,
        # which is what object.__setattr__ does for these plain fields.
        values = self.__dict__
        layout = type(self).__dict__.get("_LAYOUT_CACHE") or self._layout()
        for fname, owner, coerce, is_array in layout.coerce:
            value = values[fname]
            # Arrays given as empty lists cannot show their inner lengths:
            # check them after the others have bound the symbols.
            if is_array and type(value) is not np.ndarray and is_seq(value) and not value:
                deferred.append((fname, owner, coerce))
                continue
            values[fname] = coerce(owner, value, dims)
        for fname, owner, coerce in deferred:
            values[fname] = coerce(owner, values[fname], dims)
        for sym, lo in self.DIM_MIN.items():
            if sym in dims and dims[sym] < lo:
                name = self._name()
                owner = next(
                    f"{name}.{fn}"
                    for fn, sp in self._specs()
                    if (
                        isinstance(sp, ArraySpec)
                        and any(isinstance(parse_dim(d), tuple) and parse_dim(d)[1] == sym for d in sp.shape)
                    )
                    or (isinstance(sp, ListSpec) and sp.length == sym)
                )
                raise ProtocolError(owner, f"expected {sym} >= {lo}, got {sym} = {dims[sym]}")
        values["_dims"] = dims
        self._check()

    def _check(self) -> None:
        """Cross-field checks of one message type (override)."""

    @classmethod
    def trusted(cls, **values: Any) -> Self:
        """A message of this process's own values, as the constructor makes it, for the nodes' messages of
        every tick (what the network sends is decoded strictly, :meth:`decode`: nothing received comes here).

        The same message as ``cls(**values)`` (the same values, dtypes and read-only copies, the same bytes
        encoded, the same dimension symbols; or the same ProtocolError: tests/test_trusted.py), built without
        its generic coercion: arrays that are float64 ndarrays of the right rank are copied and checked
        finite, and the dimension symbols are bound once per combination of shapes (:data:`SHAPES_KEPT` of
        them per type; a node's arrays keep their shapes tick after tick). Whatever this path does not take
        at once (a list for an array, a missing or unknown field, a bad value) is built by the constructor.
        The checks are the type's generated builder (:func:`~rdlmpc.protocol.builders.builder`), made once."""
        return cls._trusted(values)

    @classmethod
    def _trusted(cls, values: dict[str, Any]) -> Self:
        """:meth:`trusted` of the keyword arguments ``values`` (a dict the caller gives up)."""
        build = cls.__dict__.get("_BUILDER")
        if build is None:
            build = builder(cls)
            setattr(cls, "_BUILDER", build)
        try:
            return build(values)
        except (Untrusted, ProtocolError, KeyError):  # KeyError: a required field left out
            return cls(**values)  # raises (or, values the fast paths do not take, validates)

    @classmethod
    def _dims_of(cls, values: Mapping[str, Any]) -> dict[str, int]:
        """The dimension symbols of a message's ``values`` whose arrays are all ndarrays of their spec's rank, as
        the constructor binds them, kept per combination of shapes and lengths (:data:`SHAPES_KEPT` per type; the
        dict returned is shared: never written); raises :class:`Untrusted` where the constructor refuses them."""
        layout = cls.__dict__.get("_LAYOUT_CACHE") or cls._layout()
        shapes = (*(values[f].shape for f in layout.arrays), *(len(values[f]) for f in layout.lists))
        kept = cls._shapes_kept()
        dims = kept.get(shapes)
        if dims is None:
            dims = cls._bound_dims(values)
            if len(kept) >= SHAPES_KEPT:
                kept.clear()
            kept[shapes] = dims
        return dims

    @classmethod
    def _shapes_kept(cls) -> dict[tuple, dict[str, int]]:
        """This type's dimension symbols by combination of shapes and lengths (:meth:`_dims_of`), made once: the
        same dict for good (emptied when full, never replaced), so the generated builder holds it."""
        kept = cls.__dict__.get("_SHAPES_KEPT")
        if kept is None:
            kept = {}
            setattr(cls, "_SHAPES_KEPT", kept)
        return kept

    @classmethod
    def _bound_dims(cls, own: Mapping[str, Any]) -> dict[str, int]:
        """The dimension symbols of ``own``'s shapes and lengths, bound as the constructor binds them; raises
        :class:`Untrusted` where it would refuse them."""
        layout = cls._layout()
        dims: dict[str, int] = {}
        for fname, parsed in layout.bind_arrays:
            if not bind_parsed(parsed, dims, own[fname].shape):
                raise Untrusted
        for fname, sym in layout.bind_lists:
            if dims.setdefault(sym, len(own[fname])) != len(own[fname]):
                raise Untrusted
        for sym, lo in cls.DIM_MIN.items():
            if sym in dims and dims[sym] < lo:
                raise Untrusted
        return dims

    def check_context(self, *, run: str | None = None, n_links: int | None = None) -> Self:
        """Check the message against what the receiver knows.

        Parameters
        ----------
        run : str, optional
            Expected run id.
        n_links : int, optional
            Number of agents of the system: link indices must lie in
            ``[0, n_links)`` (``-1`` stays allowed where the spec allows it).
            Array sizes are checked against the system by :meth:`check_dims`.

        Returns
        -------
        Message
            `self`, for chaining.
        """
        name = self._name()
        if run is not None and self.run != run:
            raise ProtocolError(f"{name}.run", f"expected run {run!r}, got {self.run!r}")
        if n_links is None:
            return self
        for fname, owner, is_list, minus_one_ok in self._layout().links:
            value = getattr(self, fname)
            for i, v in enumerate(value) if is_list else ((None, value),):
                if v == -1 and minus_one_ok:
                    continue
                if not 0 <= v < n_links:
                    raise ProtocolError(
                        owner if i is None else f"{owner}[{i}]",
                        f"expected link index in [0, {n_links}), got {v}",
                    )
        return self

    def check_dims(self, expected: Mapping[str, int]) -> Self:
        """Check the message's dimension symbols against what the receiver's system says.

        ``expected`` maps symbols (``"n"``, ``"ny"``, ``"m"``, ``"X"`` ...) to sizes; a symbol the
        message does not bind is skipped. Raises ProtocolError naming the first field whose
        shape disagrees, e.g. ``Estimate.x_prior: expected n = 4 for this system, got 2``.
        """
        dims = self._dims  # type: ignore[attr-defined]
        for sym, want in expected.items():
            got = dims.get(sym)
            if got is None or got == want:
                continue
            owner = next(
                (
                    f"{self._name()}.{fn}"
                    for fn, sp in self._specs()
                    if isinstance(sp, ArraySpec)
                    and any(isinstance(parse_dim(d), tuple) and parse_dim(d)[1] == sym for d in sp.shape)
                ),
                self._name(),
            )
            raise ProtocolError(owner, f"expected {sym} = {want} for this system, got {got}")
        return self

    # -- wire ---------------------------------------------------------------

    def encode(self) -> bytes:
        """Encode as a msgpack map (float64 kept bit-exact).

        Returns
        -------
        bytes
        """
        wire = type(self).__dict__.get("_WIRE_MAP")
        if wire is None:
            wire = wire_map(type(self))
            setattr(type(self), "_WIRE_MAP", wire)
        return codec.encode(wire(self))

    @classmethod
    def wire_head(cls, run: str) -> bytes:
        """The bytes every payload of this type and run begins with, up to the tick's value: the map
        header, ``schema``, ``v``, ``run`` and the key ``k`` (:meth:`encode` writes the envelope,
        then the fields in order, ``run`` and ``k`` first). A receiver that trusts a payload only
        as far as its envelope (the recorder during the run, :mod:`~rdlmpc.protocol.mcaplog`)
        compares these bytes instead of decoding; :func:`wire_tick` reads the tick after them."""
        p = msgpack.Packer(use_bin_type=True)
        return b"".join(
            (
                p.pack_map_header(len(cls._layout().keys)),
                p.pack("schema"),
                p.pack(cls.SCHEMA),
                p.pack("v"),
                p.pack(cls.VERSION),
                p.pack("run"),
                p.pack(run),
                p.pack("k"),
            )
        )

    @classmethod
    def decode(cls, data: bytes, *, run: str | None = None, n_links: int | None = None) -> Self:
        """Strictly decode a msgpack payload of this type.

        Parameters
        ----------
        data : bytes
            Payload as received.
        run : str, optional
            Reject messages of another run.
        n_links : int, optional
            Reject out-of-range link indices and chain-sized arrays of
            another size.

        Returns
        -------
        Message

        Raises
        ------
        ProtocolError
            Whatever is wrong; its ``field`` names the offending field.
        """
        msg = fast_decode(cls, data)
        if msg is not None:
            return msg.check_context(run=run, n_links=n_links)
        return cls._reference_decode(data, run=run, n_links=n_links)

    @classmethod
    def _reference_decode(cls, data: bytes, *, run: str | None = None, n_links: int | None = None) -> Self:
        """The spec engine's decode: what :mod:`~rdlmpc.protocol.codec` does not accept outright comes here,
        which upgrades an older version or gives the one-line reason naming the field."""
        payload = unpack_payload(cls._name(), data)
        return cls._from_payload(payload, run=run, n_links=n_links)

    @classmethod
    def _from_payload(cls, payload: dict, *, run: str | None, n_links: int | None) -> Self:
        version = payload.get("v")
        # The envelope and key set of a well-formed payload of this type (bool
        # is no int here); anything else is checked below, in order.
        if (
            type(version) is int
            and version == cls.VERSION
            and payload.get("schema") == cls.SCHEMA
            and payload.keys() == cls._layout().keys
        ):
            kwargs = payload.copy()
            del kwargs["schema"], kwargs["v"]
            return cls(**kwargs).check_context(run=run, n_links=n_links)
        name = cls._name()
        schema = payload.get("schema")
        if "schema" not in payload:
            raise ProtocolError(f"{name}.schema", "missing field")
        if schema != cls.SCHEMA:
            raise ProtocolError(f"{name}.schema", f"expected {cls.SCHEMA!r}, got {schema!r}")
        if "v" not in payload:
            raise ProtocolError(f"{name}.v", "missing field")
        version = payload["v"]
        if not is_int(version):
            raise ProtocolError(f"{name}.v", f"expected int, got {type_name(version)}")
        if version != cls.VERSION:
            if version not in cls.UPGRADES:
                raise ProtocolError(f"{name}.v", f"unsupported version {version}, expected {cls.VERSION}")
            payload = cls.UPGRADES[version](payload)
        names = [fname for fname, _ in cls._specs()]
        for key in payload:
            if key not in ("schema", "v") and key not in names:
                raise ProtocolError(f"{name}.{key}", "unknown field")
        for fname in names:
            if fname not in payload:
                raise ProtocolError(f"{name}.{fname}", "missing field")
        msg = cls(**{fname: payload[fname] for fname in names})
        return msg.check_context(run=run, n_links=n_links)

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-safe view: arrays as nested lists, NaN/Inf as None.

        Returns
        -------
        dict
        """
        return self._mapped(self._layout().json)

    def _mapped(self, converters: tuple[tuple[str, Callable[[Any], Any] | None], ...]) -> dict[str, Any]:
        """The envelope and every field through its converter (None: as held), in field order."""
        out: dict[str, Any] = {"schema": self.SCHEMA, "v": self.VERSION}
        values = self.__dict__
        for fname, convert in converters:
            out[fname] = values[fname] if convert is None else convert(values[fname])
        return out

    @classmethod
    def json_schema(cls, *, view: bool = False) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of the payload map.

        Parameters
        ----------
        view : bool
            Describe the JSON view (NaN-capable numbers may be null)
            instead of the msgpack payload.

        Returns
        -------
        dict
        """
        props: dict[str, Any] = {
            "schema": {"const": cls.SCHEMA},
            "v": {"const": cls.VERSION},
        }
        for f in dataclasses.fields(cls):
            s = dict(f.metadata["spec"].schema(view))
            if f.metadata.get("doc"):
                s["description"] = (
                    f.metadata["doc"] if "description" not in s else f"{f.metadata['doc']}; {s['description']}"
                )
            props[f.name] = s
        doc = (cls.__doc__ or "").strip().splitlines()
        return {
            "$schema": JSON_SCHEMA_DIALECT,
            "$id": f"urn:rdlmpc:{cls.__name__}:v{cls.VERSION}" + (":json" if view else ""),
            "title": cls.SCHEMA,
            "description": doc[0] if doc else cls.SCHEMA,
            "type": "object",
            "properties": props,
            "required": list(props),
            "additionalProperties": False,
        }

    # -- comparison ---------------------------------------------------------

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(spec.same(getattr(self, fname), getattr(other, fname)) for fname, spec in self._specs())

    __hash__ = None  # type: ignore[assignment]  # holds arrays


def message_type(
    topic: str,
    *,
    version: int = 1,
    dims: Mapping[str, int] | None = None,
    upgrades: Mapping[int, Callable[[dict], dict]] | None = None,
) -> Callable[[type], type]:
    """Declare a :class:`Message` subclass: what every type says, said once.

    It becomes a frozen dataclass with the base's bit-exact equality (``eq=False``), whose schema is
    ``rdlmpc.<ClassName>``; ``topic`` is the last chunk of its key, ``version`` its wire version,
    ``dims`` the minimum of each dimension symbol and ``upgrades`` its older versions' converters
    (:attr:`Message.UPGRADES`).
    """

    def declare(cls: type) -> type:
        cls.SCHEMA = f"rdlmpc.{cls.__name__}"
        cls.VERSION, cls.TOPIC = version, topic
        cls.DIM_MIN = dict(dims or {})
        cls.UPGRADES = dict(upgrades or {})
        return dataclass(frozen=True, eq=False)(cls)

    return declare


def link_field(doc: str = "link index", *, minimum: int = 0) -> Any:
    """A message's link index (checked against the run's links on decode)."""
    return spec_field(IntSpec(minimum=minimum, link=True), doc)


def links_field(doc: str) -> Any:
    """A list of distinct link indices."""
    return spec_field(ListSpec(IntSpec(minimum=0, link=True), unique=True), doc)


def _spec_min(spec: Spec) -> int | None:
    return getattr(spec, "minimum", None)


def unpack_payload(name: str, data: bytes) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(name, f"expected bytes, got {type(data).__name__}")
    try:
        payload = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, timestamp=0)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ProtocolError(name, f"malformed msgpack ({type(exc).__name__})") from None
    if not isinstance(payload, dict):
        raise ProtocolError(name, f"expected a map, got {type_name(payload)}")
    return payload


def wire_tick(data: bytes, pos: int) -> tuple[int, int] | None:
    """The msgpack unsigned int at ``data[pos:]`` (a tick: ``k >= 0``) and the offset after it, or None
    if there is none (another type, cut short). msgpack's shortest form is not required here: the
    strict decode, which reads it again, decides."""
    if pos >= len(data):
        return None
    tag = data[pos]
    if tag <= 0x7F:  # positive fixint
        return tag, pos + 1
    size = _UINT_SIZES.get(tag)
    if size is None or pos + 1 + size > len(data):
        return None
    return int.from_bytes(data[pos + 1 : pos + 1 + size], "big"), pos + 1 + size


#: msgpack's unsigned int tags and their sizes [bytes] (uint8, 16, 32, 64)
_UINT_SIZES = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
