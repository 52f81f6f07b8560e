"""The compiled codec of the wire messages: msgspec Structs derived from the field specs.

Each message type's field specs (:mod:`rdlmpc.protocol.fields`) are compiled once into a msgspec
Struct (``forbid_unknown_fields``, every field required, the envelope ``schema`` as its tag): the
types, the integer bounds, the name pattern, the finite floats and the counters' keys are checked
in C while msgpack is read. What a Struct cannot say (the shapes and their shared symbols,
rectangular rows, inf in a NaN-capable array, unique items, the cross-field checks) is checked
here on the decoded values, then the message is built without its constructor's coercion.

The spec engine stays the arbiter of what is wrong: whatever this path does not accept outright
(a bad payload, an older version to upgrade) is decoded again by it
(:meth:`~rdlmpc.protocol.wire.Message._reference_decode`), which gives the one-line reason naming
the field. So this path accepts a subset of what the reference accepts, with the same values
(tests/test_codec.py), and rejects with the same reasons. Imports msgspec and numpy only (no zenoh).
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

import msgspec
import numpy as np

from .fields import (
    FLOAT_MAX,
    INT64_MAX,
    INT64_MIN,
    RUN_PATTERN,
    ArraySpec,
    BoolSpec,
    CountersSpec,
    FloatSpec,
    IntSpec,
    ListSpec,
    StrSpec,
    bind_parsed,
    finite_hint,
)

if TYPE_CHECKING:
    from .wire import Message

#: msgspec's patterns are searched (``re.search``): ``\Z``, not ``$``, so a trailing newline is no match
_NAME = Annotated[str, msgspec.Meta(pattern=RUN_PATTERN.replace("$", r"\Z"))]
_FINITE = Annotated[float, msgspec.Meta(ge=-FLOAT_MAX, le=FLOAT_MAX)]  # NaN and +-inf fail a bound


class _Unaccepted(Exception):
    """This path does not accept the payload: the reference decode says why (or upgrades it)."""


def _annotation(spec: Any) -> Any:
    """The msgspec type of one field spec."""
    if isinstance(spec, IntSpec):
        lo = INT64_MIN if spec.minimum is None else max(spec.minimum, INT64_MIN)
        return Annotated[int, msgspec.Meta(ge=lo, le=INT64_MAX)]
    if isinstance(spec, FloatSpec):
        if spec.nan_ok:
            return float  # +-inf is checked after (NaN allowed, inf not: no bound says that)
        lo = -FLOAT_MAX if spec.minimum is None else max(spec.minimum, -FLOAT_MAX)
        return Annotated[float, msgspec.Meta(ge=lo, le=FLOAT_MAX)]
    if isinstance(spec, StrSpec):
        return _NAME if spec.name else str
    if isinstance(spec, BoolSpec):
        return bool
    if isinstance(spec, ArraySpec):
        t: Any = float if spec.nan_ok else _FINITE
        for _ in spec.shape:
            t = list[t]
        return t
    if isinstance(spec, ListSpec):
        return list[_annotation(spec.item)]
    if isinstance(spec, CountersSpec):
        return dict[Annotated[str, msgspec.Meta(min_length=1)], Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]]
    raise TypeError(f"no msgspec type for {spec!r}")  # pragma: no cover - a new spec kind


def _struct_of(cls: type[Message], tagged: bool) -> type[msgspec.Struct]:
    """The Struct of one message type: the envelope and every field, all required. ``tagged``: ``schema`` as
    the tag of a union (:func:`fast_decode_any`); else a field that must be present and equal (a Struct
    decoded alone takes a missing tag)."""
    fields = [("v", int)] + [(name, _annotation(spec)) for name, spec in cls._specs()]
    if tagged:
        return msgspec.defstruct(
            f"{cls.__name__}Tagged", fields, tag_field="schema", tag=cls.SCHEMA, forbid_unknown_fields=True
        )
    return msgspec.defstruct(
        f"{cls.__name__}Wire", [("schema", Literal[cls.SCHEMA]), *fields], forbid_unknown_fields=True
    )


def _array(spec: ArraySpec, value: list, dims: dict[str, int]) -> np.ndarray:
    """A decoded nested list as the spec's read-only float64 array, its symbols bound in ``dims``."""
    try:
        arr = np.array(value, dtype=np.float64)
    except ValueError:  # ragged
        raise _Unaccepted from None
    if arr.ndim < spec._ndim and arr.size == 0:
        # an empty axis hides the lengths below it ([] for a (0, 2) plan): the spec's, from the symbols bound
        # by the other fields (called last for these, as the reference does)
        arr = np.zeros(arr.shape + tuple(_filled(p, dims) for p in spec._parsed[arr.ndim :]))
    if arr.ndim != spec._ndim or (arr.shape != spec._fixed and not bind_parsed(spec._parsed, dims, arr.shape)):
        raise _Unaccepted
    if spec.nan_ok and arr.size and not math.isfinite(finite_hint(arr)) and np.isinf(arr).any():
        raise _Unaccepted
    arr.setflags(write=False)
    return arr


def _filled(p: Any, dims: dict[str, int]) -> int:
    """The length of a hidden axis: fixed, ``coef * dims[sym]`` once bound, else 0 (as the reference)."""
    if type(p) is int:
        return p
    if p is not None and p[1] in dims:
        return p[0] * dims[p[1]]
    return 0


def _converter(spec: Any):
    """How one decoded field becomes the message's value (None: as decoded), given the shared ``dims``."""
    if isinstance(spec, ArraySpec):
        return lambda value, dims: _array(spec, value, dims)
    if isinstance(spec, FloatSpec) and spec.nan_ok:

        def nan_or_finite(value: float, dims: dict[str, int]) -> float:
            if math.isinf(value):
                raise _Unaccepted
            return value

        return nan_or_finite
    if isinstance(spec, ListSpec):

        def items(value: list, dims: dict[str, int]) -> tuple:
            out = tuple(value)
            if spec.unique and len(set(out)) != len(out):
                raise _Unaccepted
            if spec.length is not None:
                bound = dims.setdefault(spec.length, len(out))
                if bound != len(out):
                    raise _Unaccepted
            return out

        return items
    return None


class Compiled:
    """One message type's Struct and its field conversions, compiled once (:func:`compiled`)."""

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.struct, self.tagged = _struct_of(cls, tagged=False), _struct_of(cls, tagged=True)
        self.decoder = msgspec.msgpack.Decoder(self.struct)
        specs = cls._specs()
        self.fields = tuple((name, _converter(spec), isinstance(spec, ArraySpec)) for name, spec in specs)
        self.quick = tuple(
            (name, spec if isinstance(spec, ArraySpec) else None, _converter(spec)) for name, spec in specs
        )
        self.build = self._generated()

    def _generated(self):
        """:meth:`build_generic` as straight-line code of this type's fields, made once from the specs (the
        same steps, without the loop over the fields; tests/test_codec.py)."""
        cls = self.cls
        env: dict[str, Any] = {
            "cls": cls,
            "new": object.__new__,
            "array": np.array,
            "chain": itertools.chain.from_iterable,
            "F64": np.float64,
            "Unaccepted": _Unaccepted,
            "isfinite": math.isfinite,
            "finite_hint": finite_hint,
            "isinf": np.isinf,
            "bound": self._build_bound,
            "dims_of": cls._dims_of,
            "kept": cls._shapes_kept(),
        }
        body = [f"if s.v != {cls.VERSION!r}:", "    raise Unaccepted", "msg = new(cls)", "d = msg.__dict__"]
        body += ["lengths = {}"]  # the list lengths' symbols: bound again by _dims_of, with the shapes
        for j, (name, spec, convert) in enumerate(self.quick):
            if spec is None:
                if convert is None:
                    body += [f"d[{name!r}] = s.{name}"]
                else:
                    env[f"convert{j}"] = convert
                    body += [f"d[{name!r}] = convert{j}(s.{name}, lengths)"]
                continue
            if spec._ndim == 2:
                # rows of floats (msgspec checked them): one flat list and a reshape, a fraction of numpy's walk of
                # the nested lists; an empty one keeps numpy's reading (its hidden axis: bound(s))
                body += [
                    f"v = s.{name}",
                    "if v:",
                    "    c = len(v[0])",
                    "    if len(set(map(len, v))) != 1:",  # ragged
                    "        raise Unaccepted",
                    "    a = array(list(chain(v)), dtype=F64).reshape(len(v), c)",
                    "else:",
                    "    return bound(s)",
                ]
            else:
                body += [
                    "try:",
                    f"    a = array(s.{name}, dtype=F64)",
                    "except ValueError:",  # ragged
                    "    raise Unaccepted from None",
                    f"if a.ndim != {spec._ndim}:",
                    "    return bound(s)",
                ]
            if spec.nan_ok:
                body += ["if a.size and not isfinite(finite_hint(a)) and isinf(a).any():", "    raise Unaccepted"]
            body += ["a.setflags(write=False)", f"d[{name!r}] = a"]
        layout = cls._layout()
        shapes = [f"d[{a!r}].shape" for a in layout.arrays] + [f"len(d[{li!r}])" for li in layout.lists]
        body += [
            f"dims = kept.get(({', '.join(shapes)}{',' if len(shapes) == 1 else ''}))",
            "d['_dims'] = dims_of(d) if dims is None else dims",
            "msg._check()",
            "return msg",
        ]
        src = "def build(s):\n" + "\n".join("    " + line for line in body) + "\n"
        exec(compile(src, f"<rdlmpc decode of {cls.__name__}>", "exec"), env)  # noqa: S102 - made from the specs
        return env["build"]

    def build_generic(self, s: msgspec.Struct) -> Message:
        """The message of a decoded Struct, checked as its constructor checks it (or :class:`_Unaccepted`); what
        :attr:`build`, generated from it, does.

        Its arrays are made first, then the dimension symbols of their shapes are bound, once per combination
        of shapes (:meth:`~rdlmpc.protocol.wire.Message._dims_of`: a sender's shapes stay the same tick after
        tick); a payload with an empty axis that hides the lengths below it takes :meth:`_build_bound`."""
        cls = self.cls
        if s.v != cls.VERSION:
            raise _Unaccepted
        values: dict[str, Any] = {}
        lengths: dict[str, int] = {}  # the list lengths' symbols: bound again by _dims_of, with the shapes
        for name, spec, convert in self.quick:
            value = getattr(s, name)
            if spec is None:
                values[name] = value if convert is None else convert(value, lengths)
                continue
            try:
                arr = np.array(value, dtype=np.float64)
            except ValueError:  # ragged
                raise _Unaccepted from None
            if arr.ndim != spec._ndim:
                return self._build_bound(s)
            if spec.nan_ok and arr.size and not math.isfinite(finite_hint(arr)) and np.isinf(arr).any():
                raise _Unaccepted
            arr.setflags(write=False)
            values[name] = arr
        msg = object.__new__(cls)
        values["_dims"] = cls._dims_of(values)
        msg.__dict__.update(values)
        msg._check()
        return msg

    def _build_bound(self, s: msgspec.Struct) -> Message:
        """:meth:`build` binding the symbols field by field, the empty arrays last (their hidden lengths are the
        other fields' symbols)."""
        cls = self.cls
        dims: dict[str, int] = {}
        values: dict[str, Any] = {}
        deferred = []
        for name, convert, is_array in self.fields:
            value = getattr(s, name)
            if is_array and not value:
                deferred.append((name, convert, value))  # after the others have bound the symbols
                continue
            values[name] = value if convert is None else convert(value, dims)
        for name, convert, value in deferred:
            values[name] = convert(value, dims)
        for sym, lo in cls.DIM_MIN.items():
            if sym in dims and dims[sym] < lo:
                raise _Unaccepted
        msg = object.__new__(cls)
        values["_dims"] = dims
        msg.__dict__.update(values)
        msg._check()
        return msg


_COMPILED: dict[type, Compiled] = {}
_ANY: list = []  # [(decoder of every type's Struct, {Struct: Compiled})], built on first use


def compiled(cls: type[Message]) -> Compiled:
    """The compiled codec of ``cls`` (built once)."""
    c = _COMPILED.get(cls)
    if c is None:
        c = _COMPILED[cls] = Compiled(cls)
    return c


def fast_decode(cls: type[Message], data: bytes) -> Message | None:
    """``data`` as a message of ``cls`` if this path accepts it outright, else None (the reference decides)."""
    c = _COMPILED.get(cls) or compiled(cls)
    try:
        return c.build(c.decoder.decode(data))
    except Exception:  # msgspec's errors, _Unaccepted, a cross-field check: the reference gives the reason
        return None


def fast_decode_any(types: tuple[type[Message], ...], data: bytes) -> Message | None:
    """``data`` as a message of any of ``types`` (by its ``schema`` tag) if this path accepts it, else None."""
    if not _ANY:
        by_struct = {compiled(t).tagged: compiled(t) for t in types}
        _ANY.append((msgspec.msgpack.Decoder(Union[tuple(by_struct)]), by_struct))  # type: ignore[misc]
    decoder, by_struct = _ANY[0]
    try:
        s = decoder.decode(data)
        return by_struct[type(s)].build(s)
    except Exception:  # every failure: the reference decode gives the reason
        return None


_ENCODER = msgspec.msgpack.Encoder()


def encode(payload: dict[str, Any]) -> bytes:
    """A payload map (envelope and fields, arrays as nested lists) as msgpack, float64 kept bit-exact."""
    return _ENCODER.encode(payload)
