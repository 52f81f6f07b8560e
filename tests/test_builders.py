"""The generated per-type code of the messages (protocol/builders.py, the decode build of protocol/codec.py)
against the generic loops it replaces, on the sample messages of tests/test_protocol.py. Pure: no processes.

tests/test_trusted.py compares the trusted builder with the constructor on random variants and
tests/test_codec.py the decode and the bytes with the spec engine; here: the generated code is made from
every type's specs, runs its own fields' checks (not the constructor's), and the decode build equals the
generic one on the payloads each sender's arrays give.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest
from test_protocol import SAMPLES

from rdlmpc.protocol import builders, codec
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.messages import Control, Estimate, Heartbeat
from rdlmpc.protocol.wire import Message


def _values(msg: Message) -> dict:
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_generated_builder_wire_map_and_decode_are_the_generic_ones(msg: Message) -> None:
    cls = type(msg)
    built = builders.builder(cls)(_values(msg))
    assert built == msg and built._dims == msg._dims  # type: ignore[attr-defined]
    # compared as bytes: the lists hold NaN (NaN != NaN), and msgpack keeps every float64 bit for bit
    assert codec.encode(builders.wire_map(cls)(msg)) == codec.encode(msg._mapped(msg._layout().wire))
    c = codec.compiled(cls)
    s = c.decoder.decode(msg.encode())
    fast, generic = c.build(s), c.build_generic(s)
    assert fast == generic == msg and fast._dims == generic._dims  # type: ignore[attr-defined]


def test_the_builder_leaves_to_the_constructor_what_it_does_not_take() -> None:
    """A list for an array, a missing or an unknown field: the builder refuses, ``trusted`` builds with the
    constructor (the same message, or its error); a non-finite array raises the constructor's one-line reason."""
    est = next(m for m in SAMPLES if isinstance(m, Estimate))
    build = builders.builder(Estimate)
    values = _values(est)
    for changed in (
        {**values, "x_prior": est.x_prior.tolist()},
        {**values, "unknown": 1},
        {k: v for k, v in values.items() if k != "sigma"},
    ):
        with pytest.raises((builders.Untrusted, KeyError)):
            build(changed)
    assert Estimate.trusted(**{**values, "x_prior": est.x_prior.tolist()}) == est
    with pytest.raises(TypeError):
        Estimate.trusted(**{**values, "unknown": 1})
    bad = est.x_prior.copy()
    bad[0] = np.inf
    with pytest.raises(ProtocolError, match=r"^Estimate.x_prior: expected finite values, got inf$"):
        Estimate.trusted(**{**values, "x_prior": bad})


def test_control_defaults_are_filled_by_the_builder() -> None:
    """A Control without a certificate part: the builder fills the defaults as the constructor does."""
    kw = dict(run="r", k=3, link=1, u=np.array([0.5]), status="", step_time=0.0, plan=np.zeros((0, 1)))
    built = builders.builder(Control)(dict(kw))
    assert built == Control(**kw) and built._dims == Control(**kw)._dims  # type: ignore[attr-defined]
    assert built.encode() == Control(**kw).encode()


def test_the_counters_fast_path_is_the_constructors() -> None:
    """A heartbeat's counters: a dict of str names and int counts is taken as it is (a copy); anything else (a
    Counter, a numpy or bool count, out of range, an empty or non-str name) goes to the spec's own check, which
    gives the constructor's message or its one-line error."""
    kw = dict(run="r", k=3, node="agent-1", seq=2, wall=1.5)
    build = builders.builder(Heartbeat)
    for stats in ({}, {"sent.Estimate": 3, "rejected": 0}, {"big": 2**63 - 1}, Counter(a=1), {"a": np.int64(4)}):
        built, ref = build({**kw, "stats": stats}), Heartbeat(**kw, stats=stats)
        assert built == ref and type(built.stats) is dict and built.stats is not stats
        assert built.encode() == ref.encode() and all(type(v) is int for v in built.stats.values())
    for stats, why in (
        ({"a": -1}, r"Heartbeat.stats\['a'\]: expected >= 0, got -1"),
        ({"a": 2**63}, r"Heartbeat.stats\['a'\]: expected a 64-bit int"),
        ({"a": True}, r"Heartbeat.stats\['a'\]: expected int, got bool"),
        ({"a": 1.0}, r"Heartbeat.stats\['a'\]: expected int, got float"),
        ({"": 1}, r"Heartbeat.stats: expected non-empty str keys"),
        ({3: 1}, r"Heartbeat.stats: expected non-empty str keys"),
    ):
        for make in (lambda s: build({**kw, "stats": s}), lambda s: Heartbeat.trusted(**kw, stats=s)):
            with pytest.raises(ProtocolError, match=why):
                make(stats)
