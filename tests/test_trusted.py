"""The trusted constructor of a node's own messages (``Message.trusted``) against the validated one.

Every message here is built both ways from the same values: the sample messages of tests/test_protocol.py with
their fields changed at random (seeded: new values of the same shapes, other shapes, non-contiguous and
writable arrays, int arrays, lists, numpy scalars, NaN and inf, fields left out or unknown). The two must give
the same message (bit for bit, the same dtypes, read-only arrays that are copies, the same dimension symbols and
the same bytes encoded) or raise the same error; and for the nodes' values (float64 arrays, Python scalars) the
trusted one must not run the constructor's coercion at all. Pure: no processes, no network.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from test_protocol import SAMPLES

from rdlmpc.protocol.fields import ArraySpec, FloatSpec, IntSpec, ListSpec, ProtocolError, StrSpec
from rdlmpc.protocol.messages import Control, Estimate, Measurement
from rdlmpc.protocol.wire import Message

#: seeded random variants of each sample message
VARIANTS_PER_SAMPLE = 150
#: at most this many fields of a variant are changed (each variant changes 0 to it, at random)
CHANGED_AT_MOST = 3


def _fields(msg: Message) -> dict[str, Any]:
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def _array_variant(rng: np.random.Generator, a: np.ndarray) -> Any:
    kind = rng.integers(9)
    shape = a.shape
    if kind == 0:  # another shape: one axis longer or shorter
        if a.ndim:
            axis = int(rng.integers(a.ndim))
            shape = tuple(s + int(rng.choice([-1, 1])) if j == axis else s for j, s in enumerate(shape))
            shape = tuple(max(0, s) for s in shape)
    values = rng.standard_normal(shape) * float(10.0 ** rng.integers(-300, 300))
    if kind == 1 and values.size:  # NaN or inf somewhere
        values.flat[int(rng.integers(values.size))] = rng.choice([math.nan, math.inf, -math.inf])
    if kind == 2 and a.ndim == 2 and a.shape[0] == a.shape[1]:  # symmetric (an Estimate's sigma, pi)
        values = values + values.T
    if kind == 3:
        return values.tolist()
    if kind == 4:
        return np.rint(values).clip(-1e6, 1e6).astype(np.int64)
    if kind == 5 and values.ndim == 2:  # a non-contiguous view of a bigger array
        return np.asfortranarray(values)[:, :]
    if kind == 6:
        return (values * 1e-300).astype(np.float32)
    if kind == 7:
        return np.full(shape, -0.0)
    return values


def _scalar_variant(rng: np.random.Generator, spec: Any, value: Any) -> Any:
    choices: list[Any]
    if isinstance(spec, FloatSpec):
        choices = [float(rng.standard_normal()), np.float64(rng.standard_normal()), math.nan, math.inf, -1.0, 0, True]
    elif isinstance(spec, IntSpec):
        choices = [int(rng.integers(0, 9)), np.int64(rng.integers(0, 9)), -1, -2, 2**63, True, 1.0]
    elif isinstance(spec, StrSpec):
        choices = ["agent-1", "r-x", "", "a\n", "ünï", 3]
    elif isinstance(spec, ListSpec):
        choices = [list(value), tuple(value), (*value, *value[:1]), [0, 1], ("a", "b"), [-1], np.array([0, 1])]
    else:
        choices = [value, not value if isinstance(value, bool) else {"a": 1}, None, np.bool_(True), {"": 1}]
    return choices[int(rng.integers(len(choices)))]


def _variant(rng: np.random.Generator, msg: Message) -> dict[str, Any]:
    values = _fields(msg)
    fs = dataclasses.fields(msg)
    for j in rng.choice(len(fs), size=min(len(fs), int(rng.integers(CHANGED_AT_MOST + 1))), replace=False):
        f = fs[j]
        spec = f.metadata["spec"]
        if isinstance(spec, ArraySpec):
            values[f.name] = _array_variant(rng, values[f.name])
        elif rng.random() < 0.05 and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            del values[f.name]  # a required field left out
        else:
            values[f.name] = _scalar_variant(rng, spec, values[f.name])
    if rng.random() < 0.02:
        values["unknown"] = 1
    return values


def _built(cls: type[Message], build: Any, values: dict[str, Any]) -> Message | str:
    try:
        return build(**values)
    except (ProtocolError, TypeError) as exc:
        return f"{type(exc).__name__}: {exc}"


def _assert_same(a: Message, b: Message, values: dict[str, Any]) -> None:
    assert a == b
    assert a.encode() == b.encode()
    assert a._dims == b._dims  # type: ignore[attr-defined]
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert type(va) is type(vb), f.name
        if isinstance(va, np.ndarray):
            assert vb.dtype == np.float64 and not vb.flags.writeable and vb.shape == va.shape, f.name
            given = values.get(f.name)
            assert not (isinstance(given, np.ndarray) and np.shares_memory(given, vb)), f"{f.name}: not a copy"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sample", range(len(SAMPLES)))
def test_trusted_is_the_validated_message_or_the_same_error(sample: int) -> None:
    msg = SAMPLES[sample]
    cls = type(msg)
    rng = np.random.default_rng(sample)
    built = 0
    for _ in range(VARIANTS_PER_SAMPLE):
        values = _variant(rng, msg)
        want = _built(cls, cls, values)
        got = _built(cls, cls.trusted, values)
        if isinstance(want, str):
            assert got == want, values
            continue
        assert not isinstance(got, str), (got, values)
        _assert_same(want, got, values)
        built += 1
    # the comparison is not only of errors: a good share of the variants are messages (a quarter of them
    # are the sample's values, and many changes keep a value the type takes)
    assert built >= VARIANTS_PER_SAMPLE // 10, built


@pytest.mark.timeout(30)
@pytest.mark.parametrize("sample", range(len(SAMPLES)))
def test_the_nodes_values_skip_the_constructor(sample: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """What a node hands over (float64 arrays, Python scalars, tuples) is built without the constructor's
    coercion, and is still the constructor's message."""
    msg = SAMPLES[sample]
    cls = type(msg)
    values = {name: np.array(v) if isinstance(v, np.ndarray) else v for name, v in _fields(msg).items()}
    want = cls(**values)

    def refused(self: Message) -> None:
        raise AssertionError("the constructor ran")

    monkeypatch.setattr(cls, "__post_init__", refused)
    got = cls.trusted(**values)
    _assert_same(want, got, values)


def test_a_trusted_message_refuses_what_the_constructor_refuses() -> None:
    """Non-finite values, asymmetric covariances and inconsistent shapes of a node's own arrays raise the
    constructor's ProtocolError, naming the field (the node then says its input is not certified)."""
    u, plan = np.array([0.5]), np.zeros((3, 1))
    with pytest.raises(ProtocolError, match=r"^Control\.u: expected finite values, got inf$"):
        Control.trusted(run="r", k=1, link=0, u=np.array([math.inf]), status="", step_time=0.0, plan=plan)
    with pytest.raises(ProtocolError, match=r"^Control\.plan: expected shape"):
        Control.trusted(run="r", k=1, link=0, u=u, status="", step_time=0.0, plan=np.zeros((3, 2)))
    sigma = np.array([[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ProtocolError, match=r"^Estimate\.sigma: expected a symmetric matrix$"):
        Estimate.trusted(
            run="r",
            k=1,
            link=0,
            x_prior=np.zeros(2),
            innovation=np.zeros(1),
            sigma=sigma,
            q_lmax=1.0,
            plan=np.zeros((0, 2)),
            pi=np.zeros((2, 2)),
        )
    with pytest.raises(ProtocolError, match=r"^Measurement\.y: expected ny >= 1, got ny = 0$"):
        Measurement.trusted(run="r", k=1, link=0, y=np.zeros(0), t=0.0)
