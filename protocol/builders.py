"""The generated per-type code of the messages a node builds and sends every tick: a builder and a wire map.

:meth:`~rdlmpc.protocol.wire.Message.trusted` and :meth:`~rdlmpc.protocol.wire.Message.encode` walked the field
specs (:mod:`rdlmpc.protocol.fields`) of a message type at every call: a loop over the fields, a call per field,
a dict of keyword arguments. Here each message type's specs are compiled once into straight-line Python (one
function per type, made with ``exec`` from the specs, so a field added to a type needs no edit here): the fast
checks of each field inline, the same fallbacks. What the generated code does not take at once (a value of
another type, out of its bounds, non-finite, a missing or unknown field) goes to the spec's own exact path or
raises :class:`~rdlmpc.protocol.fields.Untrusted`, and the caller builds the message with its constructor, which
gives the same message or the same error (tests/test_trusted.py, tests/test_builders.py). Imports numpy only
(no zenoh, no msgpack).
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .fields import (
    INT64_MAX,
    RUN_PATTERN,
    SMALL_ARRAY,
    ArraySpec,
    BoolSpec,
    CountersSpec,
    FloatSpec,
    IntSpec,
    Spec,
    StrSpec,
    Untrusted,
    check_finite,
)

if TYPE_CHECKING:
    from .wire import Message

#: a field left out of a build (it has a default)
_MISSING = object()


def _field_code(j: int, fname: str, spec: Spec, env: dict[str, Any]) -> list[str]:
    """The lines that check ``v`` (the given value of field ``fname``) and store it in ``d``, as ``spec.own`` does."""
    own, owner = f"own{j}", f"owner{j}"
    env[own], env[owner] = spec.own, env["_name"] + "." + fname
    slow = f"v = {own}({owner}, v)"
    if type(spec) in (IntSpec, FloatSpec):
        env[f"lo{j}"], env[f"hi{j}"] = spec._lo, spec._hi  # type: ignore[attr-defined]
        kind = "int" if type(spec) is IntSpec else "float"
        return [f"if type(v) is not {kind} or not lo{j} <= v <= hi{j}:", f"    {slow}", f"d[{fname!r}] = v"]
    if type(spec) is StrSpec:
        if spec.name:
            return ["if type(v) is not str or name_re(v) is None:", f"    {slow}", f"d[{fname!r}] = v"]
        return ["if type(v) is not str:", f"    {slow}", f"d[{fname!r}] = v"]
    if type(spec) is BoolSpec:
        return ["if type(v) is not bool:", f"    {slow}", f"d[{fname!r}] = v"]
    if type(spec) is CountersSpec:  # a node's counters: str names, int counts (a heartbeat's every 0.5 s)
        return [
            "if type(v) is dict and all(type(c) is int and 0 <= c <= INT64_MAX for c in v.values()) and all(",
            "    type(n) is str and n for n in v",
            "):",
            "    v = dict(v)",
            "else:",
            f"    {slow}",
            f"d[{fname!r}] = v",
        ]
    if type(spec) is ArraySpec:
        env[f"nan_ok{j}"] = spec.nan_ok
        flat = "tolist" if spec._ndim == 1 else "ravel().tolist"  # type: ignore[attr-defined]
        return [
            f"if type(v) is not ndarray or v.dtype is not F64 or v.ndim != {spec._ndim}:",  # type: ignore[attr-defined]
            "    raise Untrusted",
            "v = v.copy()",  # C order (the constructor keeps a Fortran order: the same values and bytes)
            # finite_hint inline: a number finite only if every element is
            f"if not isfinite(sum(v.{flat}()) if v.size <= {SMALL_ARRAY} else vdot(v, v)):",
            f"    check_finite({owner}, v, nan_ok{j})",
            "v.setflags(write=False)",
            f"d[{fname!r}] = v",
        ]
    return [slow, f"d[{fname!r}] = v"]


def builder(cls: type[Message]) -> Callable[[dict[str, Any]], Message]:
    """The generated builder of ``cls``: ``values`` (the keyword arguments of ``cls.trusted``) as its message, the
    dimension symbols bound from the shapes (:meth:`~rdlmpc.protocol.wire.Message._dims_of`) and its cross-field
    checks run; raises Untrusted or ProtocolError where the constructor must decide."""
    env: dict[str, Any] = {
        "_name": cls._name(),
        "cls": cls,
        "new": object.__new__,
        "ndarray": np.ndarray,
        "F64": np.dtype(np.float64),  # the canonical instance: an array's dtype is it (the fields' `is` test)
        "Untrusted": Untrusted,
        "isfinite": math.isfinite,
        "vdot": np.vdot,
        "check_finite": check_finite,
        "name_re": re.compile(RUN_PATTERN).fullmatch,
        "MISSING": _MISSING,
        "dims_of": cls._dims_of,
        "INT64_MAX": INT64_MAX,
    }
    required = 0
    body = ["msg = new(cls)", "d = msg.__dict__", "given = 0"]
    for j, f in enumerate(dataclasses.fields(cls)):
        spec = f.metadata["spec"]
        if f.default_factory is not dataclasses.MISSING or f.default is not dataclasses.MISSING:
            has_factory = f.default_factory is not dataclasses.MISSING
            env[f"default{j}"] = f.default_factory if has_factory else f.default
            body += [f"v = values.get({f.name!r}, MISSING)", "if v is MISSING:"]
            body += [f"    v = default{j}()" if has_factory else f"    v = default{j}", "else:", "    given += 1"]
        else:
            required += 1
            body += [f"v = values[{f.name!r}]"]  # KeyError: a required field left out
        body += _field_code(j, f.name, spec, env)
    layout = cls._layout()
    shapes = [f"d[{a!r}].shape" for a in layout.arrays] + [f"len(d[{li!r}])" for li in layout.lists]
    env["kept"] = cls._shapes_kept()
    body += [
        f"if given + {required} != len(values):",  # an unknown field
        "    raise Untrusted",
        # the dimension symbols of these shapes, bound once (Message._dims_of); shared: never written after
        f"dims = kept.get(({', '.join(shapes)}{',' if len(shapes) == 1 else ''}))",
        "d['_dims'] = dims_of(d) if dims is None else dims",
        "msg._check()",
        "return msg",
    ]
    src = "def build(values):\n" + "\n".join("    " + line for line in body) + "\n"
    exec(compile(src, f"<rdlmpc builder of {cls.__name__}>", "exec"), env)  # noqa: S102 - code made from the specs
    return env["build"]


def wire_map(cls: type[Message]) -> Callable[[Message], dict[str, Any]]:
    """The generated wire map of ``cls``: a message's envelope and fields as :meth:`~rdlmpc.protocol.wire.Message.
    encode` hands them to msgpack (the spec's ``to_wire`` of each field, inline for arrays), in field order."""
    env: dict[str, Any] = {}
    items = [f'"schema": {cls.SCHEMA!r}', f'"v": {cls.VERSION!r}']
    for j, (fname, spec) in enumerate(cls._specs()):
        if type(spec) is ArraySpec:
            items.append(f"{fname!r}: d[{fname!r}].tolist()")
        elif getattr(type(spec), "to_wire") is getattr(Spec, "to_wire"):
            items.append(f"{fname!r}: d[{fname!r}]")
        else:
            env[f"to_wire{j}"] = spec.to_wire
            items.append(f"{fname!r}: to_wire{j}(d[{fname!r}])")
    src = "def wire(msg):\n    d = msg.__dict__\n    return {" + ", ".join(items) + "}\n"
    exec(compile(src, f"<rdlmpc wire map of {cls.__name__}>", "exec"), env)  # noqa: S102 - code made from the specs
    return env["wire"]


__all__ = ["builder", "wire_map"]
