"""The compiled codec (protocol/codec.py) against the spec engine it sits in front of.

Every payload here is decoded both ways: the msgspec path may only accept what the reference accepts,
with the same values (bit-exact, the same dimension symbols); everything else it leaves to the
reference, whose one-line reasons the other protocol tests pin. The payloads are today's samples with
one field, key or byte changed at a time (deterministic: every sample x every mutation).
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from _fault_helpers import mutate
from test_protocol import SAMPLES

from rdlmpc.protocol import codec
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.messages import MESSAGE_TYPES, decode_any

#: seeded random mutations per message type (tests/_fault_helpers.py's, the reliability fuzz's kinds)
RANDOM_PER_TYPE = 300

#: values a hostile or broken sender may put in any field
HOSTILE = (
    None,
    True,
    0,
    -1,
    2**63,
    2**64 - 1,
    -(2**63),
    1.5,
    -0.0,
    math.nan,
    math.inf,
    -math.inf,
    "",
    "a\n",
    "r" * 65,
    b"\x00",
    [],
    [[]],
    [1.0],
    [1],
    [[1.0, 2.0], [3.0]],
    [[math.inf]],
    [[math.nan, 1.0]],
    [[[1.0]]],
    [True],
    ["a", "a"],
    [0, 0],
    [-1],
    {"": 1},
    {"a": -1},
    {"a": 1},
    {1: 1},
    msgpack.ExtType(1, b"x"),
)


def _reference(cls, data):
    try:
        return cls._reference_decode(data)
    except ProtocolError:
        return None


def _mutations(payload: dict):
    """(label, payload bytes) of one change each: a field's value, a key removed or added, the version."""
    for key in payload:
        for value in HOSTILE:
            yield f"{key}={value!r}", msgpack.packb({**payload, key: value}, use_bin_type=True)
        rest = {k: v for k, v in payload.items() if k != key}
        yield f"-{key}", msgpack.packb(rest, use_bin_type=True)
        # a key twice (msgpack maps allow it): both decoders keep the last
        pk = msgpack.Packer(use_bin_type=True)
        items = [*payload.items(), (key, 0)]
        yield f"{key} twice", pk.pack_map_header(len(items)) + b"".join(pk.pack(a) + pk.pack(b) for a, b in items)
    yield "+extra", msgpack.packb({**payload, "extra": 1}, use_bin_type=True)
    yield "v-1", msgpack.packb({**payload, "v": payload["v"] - 1}, use_bin_type=True)
    good = msgpack.packb(payload, use_bin_type=True)
    yield "trailing", good + b"\xc0"
    yield "cut", good[:-1]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sample", range(len(SAMPLES)))
def test_the_fast_path_accepts_a_subset_of_the_reference_with_the_same_values(sample: int) -> None:
    msg = SAMPLES[sample]
    cls = type(msg)
    payload = msgpack.unpackb(msg.encode(), raw=False)
    for label, data in _mutations(payload):
        ref = _reference(cls, data)
        for fast in (codec.fast_decode(cls, data), codec.fast_decode_any(MESSAGE_TYPES, data)):
            if fast is None:
                continue
            assert ref is not None, f"{cls.__name__} {label}: the fast path accepts what the reference rejects"
            assert fast == ref and fast._dims == ref._dims, f"{cls.__name__} {label}: other values"
    # the well-formed sample itself goes the fast way, and encodes to the bytes it came from
    good = msg.encode()
    assert codec.fast_decode(cls, good) == msg and codec.fast_decode(cls, good).encode() == good
    assert decode_any(good) == msg


@pytest.mark.timeout(60)
def test_random_mutations_the_fast_path_takes_are_the_references() -> None:
    """The reliability fuzz's mutations (random bytes, cut or flipped bytes, schema, version, shapes, NaN/Inf,
    junk values, missing and unknown fields), seeded: the same subset rule as above."""
    import random

    rng = random.Random(25)
    for msg in SAMPLES:
        cls = type(msg)
        for _ in range(RANDOM_PER_TYPE):
            data = mutate(rng, msg)
            ref = _reference(cls, data)
            for fast in (codec.fast_decode(cls, data), codec.fast_decode_any(MESSAGE_TYPES, data)):
                if fast is not None:
                    assert ref is not None and fast == ref and fast._dims == ref._dims, (cls.__name__, data)


def test_the_encoding_is_the_reference_bytes() -> None:
    """msgspec writes the same msgpack as msgpack-python (float64, shortest ints, str8 for 32-255 bytes), so the
    recorder's envelope bytes (Message.wire_head) and old readers see no change."""
    for msg in SAMPLES:
        assert msg.encode() == msgpack.packb(msg._mapped(msg._layout().wire), use_bin_type=True), type(msg).__name__


def test_a_rejected_payload_has_the_reference_reason() -> None:
    """What the fast path leaves goes to the spec engine: the same one-line reason as before."""
    msg = next(m for m in SAMPLES if type(m).__name__ == "Estimate")
    payload = msgpack.unpackb(msg.encode(), raw=False)
    payload["sigma"] = [[1.0, 2.0], [3.0, 1.0]]
    with pytest.raises(ProtocolError, match=r"^Estimate\.sigma: expected a symmetric matrix$"):
        type(msg).decode(msgpack.packb(payload, use_bin_type=True))
    payload["sigma"] = [[1.0, math.inf], [math.inf, 1.0]]
    with pytest.raises(ProtocolError, match=r"^Estimate\.sigma: expected finite values, got inf$"):
        decode_any(msgpack.packb(payload, use_bin_type=True))
    assert np.asarray(msg.sigma).flags.writeable is False
