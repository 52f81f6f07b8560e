"""The field specs of the wire messages: how each field is validated, encoded, shown and described.

A message field carries a spec (``spec_field(spec, doc)``: an int, float, string, bool, array of a
symbolic shape, list or counters map). The spec is what :class:`~rdlmpc.protocol.wire.Message`
runs at construction (validation and normalisation), on encoding, for the JSON view and for the
JSON Schema, so the five can never disagree. Each spec has a fast path for the common
well-formed value and an exact path (``_coerce_exact``) that gives the errors naming the field.
The names stay private: the message types (:mod:`rdlmpc.protocol.messages`) are their only users.
Imports msgpack and numpy only (no zenoh).
"""

from __future__ import annotations

import functools
import itertools
import math
import re
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Mapping, NamedTuple

import msgpack
import numpy as np

#: Allowed run ids and node names: they become key-expression chunks, so no
#: '/', wildcards ('*', '$*'), '#', '?' or whitespace can ever reach a key.
RUN_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_NAME_RE = re.compile(RUN_PATTERN)
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
FLOAT_MAX = sys.float_info.max
_F64 = np.dtype(np.float64)
# Exact types of the fast paths: subclasses (np.float64 is a float, ExtType a
# tuple) and everything else take the exact path, which gives the errors.
_FLOATS = frozenset({float})
_ROWS = frozenset({list, tuple})
_INTS = frozenset({int})
_STRS = frozenset({str})


class ProtocolError(ValueError):
    """A message, key or file that does not follow the rdlmpc protocol.

    Parameters
    ----------
    field : str
        What is wrong, e.g. ``"Estimate.sigma"`` or ``"key"``.
    reason : str
        Why, e.g. ``"expected shape (2, 2), got (2,)"``.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason

    def __reduce__(self):  # keep picklable across processes
        return (type(self), (self.field, self.reason))


class Untrusted(Exception):
    """A value :meth:`~rdlmpc.protocol.wire.Message.trusted` leaves to the message's constructor."""


def _is_name(value: object) -> bool:
    # fullmatch: `$` in a pattern would also accept a trailing newline
    return isinstance(value, str) and _NAME_RE.fullmatch(value) is not None


def is_seq(value: object) -> bool:
    # msgpack's ExtType is a namedtuple: never mistake it for an array
    return isinstance(value, (list, tuple)) and not isinstance(value, msgpack.ExtType)


def validate_run(run: object, where: str = "run") -> str:
    """Return `run` if it is a valid run id, else raise ProtocolError.

    Parameters
    ----------
    run : str
        1 to 64 characters from ``[A-Za-z0-9_-]``.
    where : str
        Field name used in the error message.
    """
    return _valid_name(run, where, "run id")


def validate_node(node: object, where: str = "node") -> str:
    """Return `node` if it is a valid node name (same alphabet as run ids)."""
    return _valid_name(node, where, "node name")


def _valid_name(value: object, where: str, what: str) -> str:
    if not isinstance(value, str):
        raise ProtocolError(where, f"expected str, got {type_name(value)}")
    if not _is_name(value):
        raise ProtocolError(where, f"invalid {what} {value!r}: expected 1-64 characters from [A-Za-z0-9_-]")
    return value


def type_name(value: object) -> str:
    if value is None:
        return "nil"
    if isinstance(value, msgpack.ExtType):
        return "ExtType"
    if isinstance(value, (list, tuple)):
        return "array"
    if isinstance(value, dict):
        return "map"
    if isinstance(value, (bytes, bytearray, memoryview)):
        return "bytes"
    return type(value).__name__


def is_int(value: object) -> bool:
    # bool is an int subclass in Python and msgpack has a distinct bool type:
    # True must never be read as a link index or a tick.
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: object) -> bool:
    return is_int(value) or (isinstance(value, (float, np.floating)))


def _fmt_shape(shape: tuple[int, ...]) -> str:
    return str(tuple(int(s) for s in shape))


# --------------------------------------------------------------------------
# Field specs
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """Base field spec; subclasses implement coerce/encode/json/schema.

    ``_coerce_exact`` is the reference validation. ``coerce`` may first try a
    fast path for the common well-formed value; whatever that path does not
    accept outright goes to ``_coerce_exact``, so both accept the same values,
    give the same results and raise the same errors.
    """

    def coerce(self, owner: str, value: Any, dims: dict[str, int]) -> Any:
        return self._coerce_exact(owner, value, dims)

    def _coerce_exact(self, owner: str, value: Any, dims: dict[str, int]) -> Any:
        raise NotImplementedError

    def own(self, owner: str, value: Any) -> Any:
        """A node's own value for this field (:meth:`~rdlmpc.protocol.wire.Message.trusted`): what
        :meth:`coerce` gives, the shared dimension symbols left to the caller (they are bound from the shapes
        and lengths of the whole message); :class:`Untrusted` for a value the constructor must take."""
        return self.coerce(owner, value, {})

    def to_wire(self, value: Any) -> Any:
        return value

    def to_json(self, value: Any) -> Any:
        return self.to_wire(value)

    def schema(self, view: bool) -> dict[str, Any]:
        raise NotImplementedError

    def same(self, a: Any, b: Any) -> bool:
        return type(a) is type(b) and a == b


def _json_schema(json_type: Any, **optional: Any) -> dict[str, Any]:
    """A field's JSON Schema: ``{"type": json_type}`` and the ``optional`` keywords that are not None."""
    return {"type": json_type, **{key: value for key, value in optional.items() if value is not None}}


def _json_number(nullable: bool) -> Any:
    """A float's JSON type: NaN is ``null`` in the JSON view of a NaN-capable field."""
    return ["number", "null"] if nullable else "number"


@dataclass(frozen=True)
class _Number(Spec):
    """A scalar of one exact type with an optional lower bound (``minimum``).

    The fast path takes a value of exactly ``_TYPE`` (bool, an int subclass, and numpy scalars
    take the exact path) in ``[max(minimum, _LOW), _HIGH]``: for floats NaN fails both
    comparisons and +-inf one of them, so it takes finite values only.
    """

    _TYPE: ClassVar[type]
    _LOW: ClassVar[float]
    _HIGH: ClassVar[float]

    minimum: float | None = None

    def __post_init__(self) -> None:
        lo = self._LOW if self.minimum is None else max(self.minimum, self._LOW)
        # the fast path's bounds and type as instance attributes: read as fast as a module constant
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_hi", self._HIGH)
        object.__setattr__(self, "_exact", self._TYPE)

    def coerce(self, owner, value, dims):
        if type(value) is self._exact and self._lo <= value <= self._hi:
            return value
        return self._coerce_exact(owner, value, dims)

    def own(self, owner, value):
        if type(value) is self._exact and self._lo <= value <= self._hi:
            return value
        return self._coerce_exact(owner, value, {})

    def _json_type(self, view: bool) -> Any:
        raise NotImplementedError

    def schema(self, view):
        return _json_schema(self._json_type(view), minimum=self.minimum)


@dataclass(frozen=True)
class IntSpec(_Number):
    _TYPE: ClassVar[type] = int
    _LOW: ClassVar[float] = INT64_MIN
    _HIGH: ClassVar[float] = INT64_MAX

    minimum: int | None = None
    link: bool = False  # a link index: checked against n_links on decode

    def _coerce_exact(self, owner, value, dims):
        if not is_int(value):
            raise ProtocolError(owner, f"expected int, got {type_name(value)}")
        value = int(value)
        if not INT64_MIN <= value <= INT64_MAX:  # other readers decode into int64
            raise ProtocolError(owner, f"expected a 64-bit int, got {value}")
        if self.minimum is not None and value < self.minimum:
            raise ProtocolError(owner, f"expected >= {self.minimum}, got {value}")
        return value

    def _json_type(self, view):
        return "integer"


@dataclass(frozen=True)
class FloatSpec(_Number):
    _TYPE: ClassVar[type] = float
    _LOW: ClassVar[float] = -FLOAT_MAX
    _HIGH: ClassVar[float] = FLOAT_MAX

    nan_ok: bool = False

    def _coerce_exact(self, owner, value, dims):
        if not _is_real(value):
            raise ProtocolError(owner, f"expected float, got {type_name(value)}")
        value = float(value)
        if math.isnan(value):
            if not self.nan_ok:
                raise ProtocolError(owner, "expected a finite value, got NaN")
        elif math.isinf(value):
            what = "a finite value or NaN" if self.nan_ok else "a finite value"
            raise ProtocolError(owner, f"expected {what}, got {value}")
        elif self.minimum is not None and value < self.minimum:
            raise ProtocolError(owner, f"expected >= {self.minimum}, got {value!r}")
        return value

    def to_json(self, value):
        return value if math.isfinite(value) else None

    def _json_type(self, view):
        return _json_number(view and self.nan_ok)

    def same(self, a, b):
        return np.float64(a).view(np.uint64) == np.float64(b).view(np.uint64)


@dataclass(frozen=True)
class StrSpec(Spec):
    name: bool = False  # restricted to RUN_PATTERN (run ids, node names)

    def coerce(self, owner, value, dims):
        if type(value) is str and (not self.name or _NAME_RE.fullmatch(value) is not None):
            return value
        return self._coerce_exact(owner, value, dims)

    def own(self, owner, value):
        if type(value) is str and (not self.name or _NAME_RE.fullmatch(value) is not None):
            return value
        return self._coerce_exact(owner, value, {})

    def _coerce_exact(self, owner, value, dims):
        if self.name:
            return str(_valid_name(value, owner, "name"))
        if not isinstance(value, str):
            raise ProtocolError(owner, f"expected str, got {type_name(value)}")
        return str(value)

    def schema(self, view):
        return _json_schema("string", pattern=RUN_PATTERN if self.name else None)


@dataclass(frozen=True)
class BoolSpec(Spec):
    def coerce(self, owner, value, dims):
        if type(value) is bool:
            return value
        return self._coerce_exact(owner, value, dims)

    def own(self, owner, value):
        return value if type(value) is bool else self._coerce_exact(owner, value, {})

    def _coerce_exact(self, owner, value, dims):
        if not isinstance(value, (bool, np.bool_)):
            raise ProtocolError(owner, f"expected bool, got {type_name(value)}")
        return bool(value)

    def schema(self, view):
        return _json_schema("boolean")


@functools.lru_cache(maxsize=None)  # a handful of spec strings, parsed once each
def parse_dim(d: int | str | None) -> tuple[int, str | None] | int | None:
    """``3 -> 3``, ``None -> None``, ``"n" -> (1, "n")``, ``"2N" -> (2, "N")``."""
    if d is None or isinstance(d, int):
        return d
    m = re.fullmatch(r"(\d*)([A-Za-z_]\w*)", d)
    if m is None:  # pragma: no cover - programming error in a spec
        raise ValueError(f"bad dimension spec {d!r}")
    return (int(m.group(1) or 1), m.group(2))


def _bind(owner: str, dims: dict[str, int], spec_dim, actual: int) -> bool:
    """Check one axis against its spec, binding symbols on first use."""
    p = parse_dim(spec_dim)
    if p is None:
        return True
    if isinstance(p, int):
        return actual == p
    coef, sym = p
    if sym in dims:
        return actual == coef * dims[sym]
    if actual % coef:
        return False
    dims[sym] = actual // coef
    return True


def _expected_shape(shape_spec, dims: dict[str, int]) -> str:
    parts = []
    for d in shape_spec:
        p = parse_dim(d)
        if p is None:
            parts.append("any")
        elif isinstance(p, int):
            parts.append(str(p))
        else:
            coef, sym = p
            parts.append(str(coef * dims[sym]) if sym in dims else str(d))
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def _nested_shape(obj: Any, ndim: int) -> tuple[int, ...]:
    # Follow the first element down at most ndim+1 levels: enough to detect a
    # wrong rank without recursing into hostile, deeply nested input.
    shape = []
    cur = obj
    while is_seq(cur) and len(shape) <= ndim:
        shape.append(len(cur))
        if not cur:
            break
        cur = cur[0]
    return tuple(shape)


def _flatten(owner: str, obj: Any, shape: tuple[int, ...], out: list[float]) -> None:
    if len(shape) == 1:
        if len(obj) != shape[0]:
            raise ProtocolError(owner, "ragged nested list")
        for x in obj:
            if not _is_real(x):
                raise ProtocolError(owner, f"expected numeric elements, got {type_name(x)}")
            out.append(float(x))
        return
    if len(obj) != shape[0]:
        raise ProtocolError(owner, "ragged nested list")
    for row in obj:
        if not is_seq(row):
            raise ProtocolError(owner, "ragged nested list")
        _flatten(owner, row, shape[1:], out)


@dataclass(frozen=True)
class ArraySpec(Spec):
    """float64 array; `shape` entries: int, None (any length) or a symbol
    such as ``"n"`` / ``"2N"`` shared between fields of one message."""

    shape: tuple[int | str | None, ...] = ()
    nan_ok: bool = False

    def __post_init__(self) -> None:
        # parsed once per spec instead of once per message
        parsed = tuple(parse_dim(d) for d in self.shape)
        object.__setattr__(self, "_ndim", len(parsed))
        object.__setattr__(self, "_parsed", parsed)
        object.__setattr__(self, "_fixed", parsed if all(type(p) is int for p in parsed) else None)

    def coerce(self, owner, value, dims):
        # Fast path: a float64 ndarray of the right rank, or a non-empty
        # rectangular (nested) list of Python floats; the rest goes exact.
        kind = type(value)
        if kind is np.ndarray and value.dtype is _F64 and value.ndim == self._ndim:
            arr = value.copy(order="K")  # as np.array(value, copy=True)
            hint = finite_hint(arr)
        elif (kind is list or kind is tuple) and value:
            flat = self._flat_floats(value)
            if flat is None:
                return self._coerce_exact(owner, value, dims)
            arr = np.array(flat, dtype=np.float64)
            if self._ndim == 2:
                arr = arr.reshape(len(value), len(value[0]))
            hint = sum(flat)  # finite only if every element is
        else:
            return self._coerce_exact(owner, value, dims)
        if arr.shape != self._fixed and not bind_parsed(self._parsed, dims, arr.shape):
            return self._coerce_exact(owner, value, dims)  # for its error message
        if not math.isfinite(hint):
            check_finite(owner, arr, self.nan_ok)
        arr.setflags(write=False)
        return arr

    def own(self, owner, value):
        # a float64 array of the right rank, as the maths hands it over: copied read-only, checked finite; its
        # shape's symbols are bound by Message.trusted. Anything else is the constructor's to take.
        if type(value) is not np.ndarray or value.dtype is not _F64 or value.ndim != self._ndim:
            raise Untrusted
        arr = value.copy(order="K")  # as np.array(value, copy=True)
        if arr.size and not math.isfinite(finite_hint(arr)):
            check_finite(owner, arr, self.nan_ok)
        arr.setflags(write=False)
        return arr

    def _flat_floats(self, value: list | tuple) -> list | tuple | None:
        """The elements of a non-empty `value` in C order if it is a rectangular
        list of Python floats of rank 1 or 2, else None."""
        if self._ndim == 1:
            return value if _FLOATS.issuperset(map(type, value)) else None
        if self._ndim != 2 or not _ROWS.issuperset(map(type, value)):
            return None
        cols = len(value[0])
        if not cols or set(map(len, value)) != {cols}:
            return None  # ragged or an empty inner axis
        flat = list(itertools.chain.from_iterable(value))
        return flat if _FLOATS.issuperset(map(type, flat)) else None

    def _coerce_exact(self, owner, value, dims):
        ndim = len(self.shape)
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "fiu":
                raise ProtocolError(owner, f"expected a float array, got dtype {value.dtype}")
            arr = np.array(value, dtype=np.float64, copy=True)
        elif is_seq(value):
            shape = _nested_shape(value, ndim)
            if len(shape) < ndim and shape and shape[-1] == 0:
                # An empty axis hides the lengths below it ([] for a (0, 2)
                # plan): take them from the spec so (0, 2) round-trips.
                fill = []
                for d in self.shape[len(shape) :]:
                    p = parse_dim(d)
                    if isinstance(p, int):
                        fill.append(p)
                    elif isinstance(p, tuple) and p[1] in dims:
                        fill.append(p[0] * dims[p[1]])
                    else:
                        fill.append(0)
                shape = shape + tuple(fill)
            if len(shape) != ndim:
                raise ProtocolError(
                    owner,
                    f"expected shape {_expected_shape(self.shape, dims)}, got {_fmt_shape(shape)}",
                )
            flat: list[float] = []
            if ndim and 0 not in shape:
                _flatten(owner, value, shape, flat)
            elif ndim and shape[0] != 0:
                # some inner axis is empty: still reject ragged rows
                _check_empty_rows(owner, value, shape)
            arr = np.array(flat, dtype=np.float64).reshape(shape)
        else:
            raise ProtocolError(owner, f"expected array, got {type_name(value)}")
        if arr.ndim != ndim:
            raise ProtocolError(
                owner,
                f"expected shape {_expected_shape(self.shape, dims)}, got {_fmt_shape(arr.shape)}",
            )
        trial = dict(dims)
        for spec_dim, actual in zip(self.shape, arr.shape):
            if not _bind(owner, trial, spec_dim, actual):
                raise ProtocolError(
                    owner,
                    f"expected shape {_expected_shape(self.shape, dims)}, got {_fmt_shape(arr.shape)}",
                )
        dims.update(trial)
        check_finite(owner, arr, self.nan_ok)
        arr.setflags(write=False)
        return arr

    def to_wire(self, value):
        return value.tolist()

    def to_json(self, value):
        # a finite hint means all elements are finite: skip isfinite
        if value.size and not math.isfinite(finite_hint(value)) and not np.isfinite(value).all():
            obj = value.astype(object)
            obj[~np.isfinite(value)] = None
            return obj.tolist()
        return value.tolist()

    def schema(self, view):
        item = _json_schema(_json_number(view and self.nan_ok))
        for d in reversed(self.shape):
            p = parse_dim(d)
            fixed = p if isinstance(p, int) else None
            item = _json_schema("array", items=item, minItems=fixed, maxItems=fixed)
        item["description"] = (
            "float64 array, shape ("
            + ", ".join("any" if d is None else str(d) for d in self.shape)
            + ("," if len(self.shape) == 1 else "")
            + ")"
        )
        return item

    def same(self, a, b):
        return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def bind_parsed(parsed: tuple, dims: dict[str, int], shape: tuple[int, ...]) -> bool:
    """`_bind` over all axes with pre-parsed dims; binds `dims` only on success."""
    new: dict[str, int] = {}
    for p, actual in zip(parsed, shape):
        if p is None:
            continue
        if type(p) is int:
            if actual != p:
                return False
            continue
        coef, sym = p
        bound = dims.get(sym, new.get(sym))
        if bound is not None:
            if actual != coef * bound:
                return False
        elif actual % coef:
            return False
        else:
            new[sym] = actual // coef
    if new:
        dims.update(new)
    return True


#: the size up to which a pass over an array's elements as Python floats beats a numpy call (:func:`finite_hint`)
SMALL_ARRAY = 16


def finite_hint(arr: np.ndarray) -> float:
    """A number that is finite only if every element of float64 `arr` is.

    NaN and inf propagate through a sum (a sum of squares for big arrays,
    where numpy beats a Python sum); a finite overflow only costs the exact
    check that follows a non-finite hint.
    """
    if arr.size > SMALL_ARRAY:
        return np.vdot(arr, arr)
    return sum(arr.tolist() if arr.ndim == 1 else arr.ravel().tolist())


def check_finite(owner: str, arr: np.ndarray, nan_ok: bool) -> None:
    if arr.size:
        finite = np.isfinite(arr)
        if not finite.all():
            bad = arr[~finite]
            if np.isinf(bad).any():
                what = "finite values or NaN" if nan_ok else "finite values"
                raise ProtocolError(owner, f"expected {what}, got inf")
            if not nan_ok:
                raise ProtocolError(owner, "expected finite values, got NaN")


def _check_empty_rows(owner: str, obj: Any, shape: tuple[int, ...]) -> None:
    if len(obj) != shape[0]:
        raise ProtocolError(owner, "ragged nested list")
    for row in obj:
        if not is_seq(row):
            raise ProtocolError(owner, "ragged nested list")
        if len(shape) > 1:
            _check_empty_rows(owner, row, shape[1:])


@dataclass(frozen=True)
class ListSpec(Spec):
    """List of ints or strs, stored as a tuple (messages are immutable)."""

    item: Spec = StrSpec()
    length: str | None = None  # symbol shared with array dims
    unique: bool = False

    def coerce(self, owner, value, dims):
        kind = type(value)
        if (kind is list or kind is tuple) and self._items_ok(value):
            out = tuple(value)
            if (self.length is None or _bind(owner, dims, self.length, len(out))) and (
                not self.unique or len(set(out)) == len(out)
            ):
                return out
        return self._coerce_exact(owner, value, dims)

    def _items_ok(self, value: list | tuple) -> bool:
        """Every item is what `item.coerce` returns unchanged (plain str, or
        plain in-range int); other item specs always take the exact path."""
        item = self.item
        if type(item) is StrSpec and not item.name:
            return _STRS.issuperset(map(type, value))
        if type(item) is IntSpec:
            return _INTS.issuperset(map(type, value)) and (
                not value or (min(value) >= item._lo and max(value) <= INT64_MAX)
            )
        return False

    def _coerce_exact(self, owner, value, dims):
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not is_seq(value):
            raise ProtocolError(owner, f"expected array, got {type_name(value)}")
        if self.length is not None and not _bind(owner, dims, self.length, len(value)):
            raise ProtocolError(owner, f"expected {dims[self.length]} items, got {len(value)}")
        out = tuple(self.item.coerce(f"{owner}[{i}]", x, dims) for i, x in enumerate(value))
        if self.unique and len(set(out)) != len(out):
            raise ProtocolError(owner, "expected unique items")
        return out

    def to_wire(self, value):
        return list(value)

    def schema(self, view):
        return _json_schema("array", items=self.item.schema(view), uniqueItems=True if self.unique else None)


@dataclass(frozen=True)
class CountersSpec(Spec):
    """``dict[str, int]`` of non-negative counters."""

    def _coerce_exact(self, owner, value, dims):
        if not isinstance(value, Mapping):
            raise ProtocolError(owner, f"expected map, got {type_name(value)}")
        out: dict[str, int] = {}
        for key, count in value.items():
            if not isinstance(key, str) or not key:
                raise ProtocolError(owner, f"expected non-empty str keys, got {key!r}")
            if not is_int(count):
                raise ProtocolError(f"{owner}[{key!r}]", f"expected int, got {type_name(count)}")
            if not 0 <= count <= INT64_MAX:
                if count > INT64_MAX:
                    raise ProtocolError(f"{owner}[{key!r}]", f"expected a 64-bit int, got {int(count)}")
                raise ProtocolError(f"{owner}[{key!r}]", f"expected >= 0, got {int(count)}")
            out[key] = int(count)
        return out

    def to_wire(self, value):
        return dict(value)

    def schema(self, view):
        return {
            "type": "object",
            "propertyNames": {"minLength": 1},
            "additionalProperties": {"type": "integer", "minimum": 0},
        }


def spec_field(spec: Spec, doc: str = "", **default: Any) -> Any:
    """A message field: its spec and doc; ``default_factory=`` for a field that may be left out
    when a message is built (never on the wire: decoding still wants every field)."""
    return field(metadata={"spec": spec, "doc": doc}, **default)


class Layout(NamedTuple):
    """What the per-message loops need of one message type, derived once."""

    #: (field, "Type.field", spec.coerce, is an array) in field order
    coerce: tuple[tuple[str, str, Callable[[str, Any, dict[str, int]], Any], bool], ...]
    #: (field, spec.to_wire or None for the identity): the reference of the generated builders.wire_map
    wire: tuple[tuple[str, Callable[[Any], Any] | None], ...]
    #: (field, spec.to_json or None for the identity)
    json: tuple[tuple[str, Callable[[Any], Any] | None], ...]
    #: every key of a well-formed payload: the envelope and the fields
    keys: frozenset[str]
    #: link-index fields: (field, "Type.field", is a list, -1 allowed)
    links: tuple[tuple[str, str, bool, bool], ...]
    #: what binds the dimension symbols: the array fields and the lists with a length symbol
    arrays: tuple[str, ...]
    lists: tuple[str, ...]
    #: (field, parsed shape of its spec) of each array field, and (field, symbol) of each list with a length
    bind_arrays: tuple[tuple[str, tuple], ...]
    bind_lists: tuple[tuple[str, str], ...]
