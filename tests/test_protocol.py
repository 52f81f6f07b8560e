"""Wire messages and key expressions: round trips, strict rejection, schemas."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from typing import Any, Callable

import msgpack
import numpy as np
import pytest

from rdlmpc.protocol import keys
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.messages import (
    MESSAGE_TYPES,
    Certificate,
    Control,
    Estimate,
    Heartbeat,
    Measurement,
    NodeLog,
    Plan,
    PlantStats,
    PlantTruth,
    RunEvent,
    by_schema,
    decode_any,
    system_dims,
)
from rdlmpc.protocol.plugplay import TopologyApplied, TopologyDecision, TopologyReport, TopologyRequest
from rdlmpc.protocol.wire import Message

RUN = "run-1"
NAN = float("nan")
# values whose float64 bits a lossy path would change
TRICKY = [0.1, -0.0, 5e-324, 1.7976931348623157e308, 1 / 3, -2.5e-300, math.pi]


def make_samples(rng: np.random.Generator | None = None) -> list[Message]:
    """At least one message of every type, with awkward float64 values."""
    rng = rng or np.random.default_rng(0)

    def arr(*shape: int) -> np.ndarray:
        a = rng.standard_normal(shape) * 10.0 ** rng.integers(-300, 300, size=shape)
        flat = a.reshape(-1)
        for i, t in zip(range(flat.size), TRICKY):
            flat[i] = t
        return a

    sig = np.array([[TRICKY[0], TRICKY[4]], [TRICKY[4], TRICKY[2]]])  # symmetric
    return [
        Measurement(run=RUN, k=0, link=0, y=arr(1), t=0.1),
        Measurement(run=RUN, k=2**40, link=7, y=[-0.0], t=5e-324),
        Estimate(
            run=RUN,
            k=3,
            link=1,
            x_prior=arr(2),
            innovation=arr(1),
            sigma=sig,
            q_lmax=NAN,
            plan=np.zeros((0, 2)),
            pi=0.5 * sig,
        ),
        Estimate(
            run=RUN,
            k=4,
            link=2,
            x_prior=arr(2),
            innovation=arr(1),
            sigma=np.eye(2),
            q_lmax=1 / 3,
            plan=arr(5, 2),
            pi=np.zeros((2, 2)),
        ),
        # a Control with its certificate part: the check of its input against certificate k = 5 of link 2
        Control(
            run=RUN,
            k=7,
            link=2,
            u=arr(1),
            status="reused",
            step_time=0.02,
            plan=np.zeros((0, 1)),
            certificate=5,
            neighbours_missing=[1, 3],
            alpha=0.5,
            beta=1e-3,
            fallback=False,
            solver_status="reused",
            lmi_min_eig=arr(3),
            solve_time=0.01,
            detail="",
            applied="qp",
            margin=1e-3,
            x_hat=arr(2),
            z_hat=arr(2),
            chi2=9.21,
            error_shape=arr(2, 2),
            z_radius=0.5,
            ball="error",
        ),
        Control(run=RUN, k=3, link=1, u=arr(3), status="optimal", step_time=0.0, plan=arr(2, 3)),
        Certificate(
            run=RUN,
            k=5,
            link=2,
            gamma=12.5,
            Q=arr(2, 2),
            F=arr(1, 2),
            K=arr(1, 2),
            lmi_names=["a", "b", "c"],
            containment_multiplier=0.25,
        ),
        Certificate(
            run=RUN,
            k=0,
            link=-1,
            gamma=3.0,
            Q=arr(4, 4),
            F=arr(2, 4),
            K=np.zeros((2, 0)),
            lmi_names=[],
            containment_multiplier=NAN,
        ),
        PlantTruth(run=RUN, k=9, x=arr(6), weights=arr(6), w=arr(6), v_noise=arr(3), t=0.9),
        PlantStats(
            run=RUN,
            k=9,
            u_applied=arr(3),
            held=[2],
            zeroed=[],
            planned=(),
            deadline_misses_total=4,
            tick_wall=0.003,
            stage_cost=2.25,
        ),
        Heartbeat(run=RUN, k=9, node="agent-0", seq=17, wall=1.7e9, stats={"rejected": 2}),
        Heartbeat(run=RUN, k=0, node="plant", seq=0, wall=0.0, stats={}),
        Heartbeat(run=RUN, k=0, node="recorder", seq=0, wall=0.0, stats={}),
        Heartbeat(run=RUN, k=0, node="central", seq=1, wall=0.0, stats={"x": 0}),
        RunEvent(run=RUN, k=0, node="agent-3", event="started", detail="pid 42"),
        # a general system's agent: three states, two outputs (the sizes are the message's own)
        Measurement(run=RUN, k=1, link=3, y=arr(2), t=0.1),
        Estimate(
            run=RUN,
            k=1,
            link=3,
            x_prior=arr(3),
            innovation=arr(2),
            sigma=np.diag([1.0, 2.0, 0.5]),
            q_lmax=0.25,
            plan=arr(4, 3),
            pi=np.diag([0.5, 0.0, 0.25]),
        ),
        NodeLog(
            run=RUN,
            k=7,
            node="plant",
            level=30,
            logger="rdlmpc",
            text="rejected message on …: ünïcode",
            file="/x/plant/node.py",
            line=120,
            wall=TRICKY[4],
            dropped=0,
        ),
        RunEvent(run=RUN, k=9, node="plant", event="stopped", detail="", counters={"sent.RunEvent": 1}),
        # a cooperative iterate's plan (rd_lmpc.iterations), with its terminal weight; NaN: no certificate
        Plan(run=RUN, k=6, link=1, iteration=2, plan=arr(20, 2), terminal_weight=arr(2, 2)),
        Plan(run=RUN, k=0, link=0, iteration=0, plan=np.zeros((0, 2)), terminal_weight=np.full((2, 2), NAN)),
        # plug and play: a change of the topology asked, decided and applied (protocol/plugplay.py)
        TopologyRequest(run=RUN, k=30, kind="join", agent="link2", x0=arr(2), source="schedule"),
        TopologyDecision(
            run=RUN,
            k=30,
            kind="join",
            agent="link2",
            accepted=False,
            reason="agent 'link1' …: ünï",
            affected=(1, 2),
            certified=(2,),
            decide_time=TRICKY[4],
            source="schedule",
        ),
        TopologyApplied(run=RUN, k=60, kind="leave", agent="link0", present=(1, 2)),
        TopologyReport(
            run=RUN,
            k=30,
            kind="join",
            agent="link2",
            node="agent-1",
            redesigned=True,
            certified=False,
            what="eq. 20 …: ünï",
            q_lmax=0.0,
            beta=TRICKY[4],
            capacity=0.0,
            report_time=TRICKY[4],
        ),
    ]


SAMPLES = make_samples()


def bits(value: Any) -> Any:
    """float64 bits of every float inside `value` (for bit-exact comparisons)."""
    if isinstance(value, np.ndarray):
        return (value.shape, value.dtype.str, value.view(np.uint64).tolist())
    if isinstance(value, float):
        return ("f", np.float64(value).view(np.uint64).item())
    if isinstance(value, (list, tuple)):
        return [bits(v) for v in value]
    if isinstance(value, dict):
        return {k: bits(v) for k, v in value.items()}
    return value


def field_names(cls: type[Message]) -> list[str]:
    import dataclasses

    return [f.name for f in dataclasses.fields(cls)]


def payload_of(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def repack(payload: dict) -> bytes:
    return msgpack.packb(payload, use_bin_type=True)


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------


def test_every_type_has_samples_and_unique_schema():
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)
    assert len({t.SCHEMA for t in MESSAGE_TYPES}) == len(MESSAGE_TYPES)
    # version 2: the types whose shapes follow the system (n_x, n_y per agent; whole-system sizes),
    # Control with its input plan, the Certificate with the applied input's margin and the estimates
    # it is about (issue 14); version 3: PlantStats with the planned links, 4 with the scheduled ones;
    # RunEvent 2: its counters field; Estimate 3 with the model-error shape pi, Certificate 3 with the error
    # shape and the containment multiplier (issue 24)
    # Control 3 and Certificate 4: the certificate split by rate (protocol/legacy.py reads the older ones)
    versions = {Measurement: 2, Estimate: 3, PlantTruth: 2, Control: 3, PlantStats: 4, Certificate: 4, RunEvent: 2}
    for t in MESSAGE_TYPES:
        assert t.SCHEMA.startswith("rdlmpc.") and t.VERSION == versions.get(t, 1) and t.TOPIC
        assert by_schema(t.SCHEMA) is t


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_bit_exact(msg: Message):
    data = msg.encode()
    n_links = 3 if isinstance(msg, (PlantTruth, PlantStats)) else 8
    for back in (
        type(msg).decode(data),
        decode_any(data),
        decode_any(bytearray(data)),
        type(msg).decode(memoryview(data), run=RUN, n_links=n_links),
    ):
        assert type(back) is type(msg)
        assert back == msg
        for name in field_names(type(msg)):
            assert bits(getattr(back, name)) == bits(getattr(msg, name)), name
        for name in field_names(type(msg)):
            v = getattr(back, name)
            if isinstance(v, np.ndarray):
                assert v.dtype == np.float64 and not v.flags.writeable
    # deterministic encoding: re-encoding the decoded message gives the same bytes
    assert type(msg).decode(data).encode() == data


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_wire_map_has_envelope_and_fields(msg: Message):
    payload = payload_of(msg)
    assert list(payload)[:2] == ["schema", "v"]
    assert payload["schema"] == type(msg).SCHEMA and payload["v"] == type(msg).VERSION
    assert set(payload) == {"schema", "v", *field_names(type(msg))}


def test_tricky_floats_survive():
    m = Control(run=RUN, k=0, link=0, u=np.array(TRICKY), status="", step_time=0.0, plan=np.zeros((0, len(TRICKY))))
    back = Control.decode(m.encode())
    assert back.u.view(np.uint64).tolist() == np.array(TRICKY).view(np.uint64).tolist()
    assert math.copysign(1.0, back.u[1]) == -1.0  # -0.0 kept


def test_construction_copies_and_freezes():
    u = np.array([1.0, 2.0])
    m = Control(run=RUN, k=0, link=0, u=u, status="", step_time=0.0, plan=np.zeros((0, 2)))
    u[0] = 99.0
    assert m.u[0] == 1.0
    with pytest.raises(ValueError):
        m.u[0] = 3.0
    with pytest.raises(AttributeError):
        m.k = 3  # type: ignore[misc]
    # numpy scalars are accepted and normalised to Python types
    m2 = Control(
        run=RUN, k=np.int64(3), link=np.int32(1), u=[np.float32(0.5)], status="", step_time=0.0, plan=np.zeros((0, 1))
    )
    assert type(m2.k) is int and type(m2.link) is int
    assert Control.decode(m2.encode()) == m2


def test_equality_is_bit_exact():
    a = Measurement(run=RUN, k=0, link=0, y=[0.0], t=0.0)
    assert a == Measurement(run=RUN, k=0, link=0, y=[0.0], t=0.0)
    assert a != Measurement(run=RUN, k=0, link=0, y=[-0.0], t=0.0)
    assert a != Measurement(run=RUN, k=1, link=0, y=[0.0], t=0.0)


def test_int_accepted_for_float():
    p = payload_of(SAMPLES[0])
    p["t"] = 3
    m = Measurement.decode(repack(p))
    assert type(m.t) is float and m.t == 3.0
    p["y"] = [2]
    assert Measurement.decode(repack(p)).y.dtype == np.float64


def test_empty_plan_keeps_shape():
    est = SAMPLES[2]
    assert payload_of(est)["plan"] == []
    assert Estimate.decode(est.encode()).plan.shape == (0, 2)
    cert = SAMPLES[7]
    assert Certificate.decode(cert.encode()).K.shape == (2, 0)


# --------------------------------------------------------------------------
# Rejections: (sample index, mutation, exact message or regex)
# --------------------------------------------------------------------------

Mut = Callable[[dict], Any]


def setf(name: str, value: Any) -> Mut:
    def f(p: dict) -> None:
        p[name] = value

    return f


def delf(name: str) -> Mut:
    def f(p: dict) -> None:
        del p[name]

    return f


EST, MEAS, CTRL_CERT, CTRL, CERT, CERT_CENTRAL, TRUTH, STATS, HB, EV = 2, 0, 4, 5, 6, 7, 8, 9, 10, 14

REJECTIONS: list[tuple[str, int, Mut, str]] = [
    ("missing", EST, delf("sigma"), "Estimate.sigma: missing field"),
    ("missing-schema", EST, delf("schema"), "Estimate.schema: missing field"),
    ("missing-v", EST, delf("v"), "Estimate.v: missing field"),
    ("unknown", EST, setf("foo", 1), "Estimate.foo: unknown field"),
    (
        "schema",
        EST,
        setf("schema", "rdlmpc.Control"),
        "Estimate.schema: expected 'rdlmpc.Estimate', got 'rdlmpc.Control'",
    ),
    ("version", EST, setf("v", 4), "Estimate.v: unsupported version 4, expected 3"),
    ("version-old", EST, setf("v", 1), "Estimate.v: unsupported version 1, expected 3"),
    ("version-ctrl", CTRL, setf("v", 1), "Control.v: unsupported version 1, expected 3"),
    ("version-bool", EST, setf("v", True), "Estimate.v: expected int, got bool"),
    ("bool-int", EST, setf("link", True), "Estimate.link: expected int, got bool"),
    ("float-int", EST, setf("k", 1.0), "Estimate.k: expected int, got float"),
    ("str-float", MEAS, setf("t", "0.1"), "Measurement.t: expected float, got str"),
    ("bool-float", MEAS, setf("t", False), "Measurement.t: expected float, got bool"),
    ("nil-float", MEAS, setf("t", None), "Measurement.t: expected float, got nil"),
    ("bytes-str", EST, setf("run", b"run-1"), "Estimate.run: expected str, got bytes"),
    ("shape", EST, setf("sigma", [1.0, 2.0]), "Estimate.sigma: expected shape (2, 2), got (2,)"),
    ("shape-3d", EST, setf("sigma", [[[1.0]]]), "Estimate.sigma: expected shape (2, 2), got (1, 1, 1)"),
    # x_prior binds n = 3 (any n is well-formed); sigma must then agree with it
    ("shape-len", EST, setf("x_prior", [1.0, 2.0, 3.0]), "Estimate.sigma: expected shape (3, 3), got (2, 2)"),
    ("meas-empty", MEAS, setf("y", []), "Measurement.y: expected ny >= 1, got ny = 0"),
    ("est-no-output", EST, setf("innovation", []), "Estimate.innovation: expected ny >= 1, got ny = 0"),
    ("shape-empty", EST, setf("sigma", []), "Estimate.sigma: expected shape (2, 2), got (0, 2)"),
    ("scalar-array", EST, setf("x_prior", 1.0), "Estimate.x_prior: expected array, got float"),
    ("plan-cols", EST, setf("plan", [[1.0, 2.0, 3.0]]), "Estimate.plan: expected shape (any, 2), got (1, 3)"),
    ("ragged", EST, setf("sigma", [[1.0, 0.0], [0.0]]), "Estimate.sigma: ragged nested list"),
    ("ragged-row", EST, setf("sigma", [[1.0, 0.0], 0.0]), "Estimate.sigma: ragged nested list"),
    ("elem-str", EST, setf("x_prior", [1.0, "a"]), "Estimate.x_prior: expected numeric elements, got str"),
    ("elem-bool", EST, setf("x_prior", [True, 1.0]), "Estimate.x_prior: expected numeric elements, got bool"),
    ("elem-list", EST, setf("x_prior", [1.0, [2.0]]), "Estimate.x_prior: expected numeric elements, got array"),
    ("nan", EST, setf("x_prior", [NAN, 0.0]), "Estimate.x_prior: expected finite values, got NaN"),
    ("inf", EST, setf("sigma", [[math.inf, 0.0], [0.0, 1.0]]), "Estimate.sigma: expected finite values, got inf"),
    ("q-inf", EST, setf("q_lmax", -math.inf), "Estimate.q_lmax: expected a finite value or NaN, got -inf"),
    ("t-nan", MEAS, setf("t", NAN), "Measurement.t: expected a finite value, got NaN"),
    ("asym", EST, setf("sigma", [[1.0, 0.5], [0.0, 1.0]]), "Estimate.sigma: expected a symmetric matrix"),
    ("neg-tick", EST, setf("k", -1), "Estimate.k: expected >= 0, got -1"),
    ("big-tick", EST, setf("k", 2**64 - 1), "Estimate.k: expected a 64-bit int, got 18446744073709551615"),
    ("hb-big", HB, setf("stats", {"n": 2**63}), "Heartbeat.stats['n']: expected a 64-bit int, got 9223372036854775808"),
    ("neg-link", EST, setf("link", -1), "Estimate.link: expected >= 0, got -1"),
    (
        "run-slash",
        EST,
        setf("run", "a/b"),
        "Estimate.run: invalid name 'a/b': expected 1-64 characters from [A-Za-z0-9_-]",
    ),
    ("run-empty", EST, setf("run", ""), "Estimate.run: invalid name '': expected 1-64 characters from [A-Za-z0-9_-]"),
    (
        "run-long",
        EST,
        setf("run", "r" * 65),
        f"Estimate.run: invalid name '{'r' * 65}': expected 1-64 characters from [A-Za-z0-9_-]",
    ),
    ("u-empty", CTRL, setf("u", []), "Control.u: expected shape (3,), got (0,)"),  # m from the plan's width
    ("status-int", CTRL, setf("status", 0), "Control.status: expected str, got int"),
    # a certificate is a solution of eq. 20: finite (a tick without one has no certificate in force)
    ("cert-nan", CERT, setf("gamma", NAN), "Certificate.gamma: expected a finite value, got NaN"),
    ("cert-nan-Q", CERT, setf("Q", [[NAN, 0.0], [0.0, 1.0]]), "Certificate.Q: expected finite values, got NaN"),
    ("cert-status", CERT, setf("status", "optimal"), "Certificate.status: unknown field"),  # the Control's
    # NaN alpha and beta travel only without a certificate in force (eq. 20 had no solution)
    ("cert-alpha-nan", CTRL_CERT, setf("alpha", NAN), "Control.alpha: NaN allowed only without a certificate in force"),
    ("cert-beta-nan", CTRL_CERT, setf("beta", NAN), "Control.beta: NaN allowed only without a certificate in force"),
    (
        "cert-alpha-inf",
        CTRL_CERT,
        setf("alpha", float("inf")),
        "Control.alpha: expected a finite value or NaN, got inf",
    ),
    ("cert-F", CERT, setf("F", [[1.0, 2.0, 3.0]]), "Certificate.F: expected shape (m, 2), got (1, 3)"),
    ("cert-K", CERT, setf("K", [[1.0], [2.0]]), "Certificate.K: expected shape (1, p), got (2, 1)"),
    ("cert-names", CTRL_CERT, setf("lmi_min_eig", [[1.0]]), "Control.lmi_min_eig: expected shape (L,), got (1, 1)"),
    ("cert-name-type", CERT, setf("lmi_names", ["a", 1, "c"]), "Certificate.lmi_names[1]: expected str, got int"),
    ("cert-link", CERT, setf("link", -2), "Certificate.link: expected >= -1, got -2"),
    ("cert-id", CTRL_CERT, setf("certificate", -2), "Control.certificate: expected >= -1, got -2"),
    (
        "cert-shape",
        CTRL_CERT,
        setf("error_shape", [[1.0, 2.0, 3.0]]),
        "Control.error_shape: expected shape (2, 2), got (1, 3)",
    ),
    ("cert-fallback", CTRL_CERT, setf("fallback", 0), "Control.fallback: expected bool, got int"),
    ("cert-solve", CTRL_CERT, setf("solve_time", -1.0), "Control.solve_time: expected >= 0.0, got -1.0"),
    (
        "cert-miss-dup",
        CTRL_CERT,
        setf("neighbours_missing", [1, 1]),
        "Control.neighbours_missing: expected unique items",
    ),
    (
        "cert-miss-neg",
        CTRL_CERT,
        setf("neighbours_missing", [-1]),
        "Control.neighbours_missing[0]: expected >= 0, got -1",
    ),
    ("truth-alpha", TRUTH, setf("alpha", [1.0, 2.0]), "PlantTruth.alpha: unknown field"),  # now `weights`
    ("truth-v1", TRUTH, setf("v", 1), "PlantTruth.v: unsupported version 1, expected 2"),
    ("truth-odd", TRUTH, setf("x", [1.0, 2.0, 3.0]), "PlantTruth.w: expected shape (3,), got (6,)"),
    ("truth-empty", TRUTH, setf("weights", []), "PlantTruth.weights: expected W >= 1, got W = 0"),
    ("truth-y", TRUTH, setf("v_noise", []), "PlantTruth.v_noise: expected Y >= 1, got Y = 0"),
    ("stats-empty", STATS, setf("u_applied", []), "PlantStats.u_applied: expected U >= 1, got U = 0"),
    ("truth-w", TRUTH, setf("w", [1.0, 2.0]), "PlantTruth.w: expected shape (6,), got (2,)"),
    ("stats-held", STATS, setf("held", [2, 2]), "PlantStats.held: expected unique items"),
    ("stats-held-type", STATS, setf("held", 2), "PlantStats.held: expected array, got int"),
    (
        "stats-misses",
        STATS,
        setf("deadline_misses_total", -3),
        "PlantStats.deadline_misses_total: expected >= 0, got -3",
    ),
    ("hb-neg", HB, setf("stats", {"rejected": -1}), "Heartbeat.stats['rejected']: expected >= 0, got -1"),
    ("hb-bool", HB, setf("stats", {"rejected": True}), "Heartbeat.stats['rejected']: expected int, got bool"),
    ("hb-map", HB, setf("stats", [1]), "Heartbeat.stats: expected map, got array"),
    ("hb-key", HB, setf("stats", {"": 1}), "Heartbeat.stats: expected non-empty str keys, got ''"),
    ("hb-seq", HB, setf("seq", -1), "Heartbeat.seq: expected >= 0, got -1"),
    (
        "hb-node",
        HB,
        setf("node", "agent 0"),
        "Heartbeat.node: invalid name 'agent 0': expected 1-64 characters from [A-Za-z0-9_-]",
    ),
    (
        "ev-node",
        EV,
        setf("node", "a*"),
        "RunEvent.node: invalid name 'a*': expected 1-64 characters from [A-Za-z0-9_-]",
    ),
    ("ev-ext", EV, setf("detail", msgpack.ExtType(5, b"x")), "RunEvent.detail: expected str, got ExtType"),
    (
        "ev-counters",
        EV,
        setf("counters", {"sent.Control": "3"}),
        "RunEvent.counters['sent.Control']: expected int, got str",
    ),
    ("ev-no-counters", EV, delf("counters"), "RunEvent.counters: missing field"),
]


# decode_any dispatches on "schema", so it reports these differently
ANY_DIFFERS = {
    "missing-schema": "Message.schema: missing field",
    # an Estimate relabelled: Control 3 (the Estimate's version too) has no field x_prior
    "schema": "Control.x_prior: unknown field",
}


@pytest.mark.parametrize("case", REJECTIONS, ids=[c[0] for c in REJECTIONS])
def test_rejections(case):
    _, idx, mutate, expected = case
    msg = SAMPLES[idx]
    payload = payload_of(msg)
    mutate(payload)
    data = repack(payload)
    for decoder in (type(msg).decode, decode_any):
        with pytest.raises(ProtocolError) as info:
            decoder(data)
        if decoder is decode_any and case[0] in ANY_DIFFERS:
            assert str(info.value) == ANY_DIFFERS[case[0]]
            continue
        assert str(info.value) == expected
        assert isinstance(info.value, ValueError)
        assert expected.startswith(info.value.field + ": ")
        assert info.value.reason == expected[len(info.value.field) + 2 :]


def test_decode_context_checks():
    est = SAMPLES[2]
    with pytest.raises(ProtocolError, match=r"^Estimate\.run: expected run 'other', got 'run-1'$"):
        Estimate.decode(est.encode(), run="other")
    with pytest.raises(ProtocolError, match=r"^Estimate\.link: expected link index in \[0, 1\), got 1$"):
        decode_any(est.encode(), n_links=1)
    Estimate.decode(est.encode(), run=RUN, n_links=2)
    # the central certificate (-1) is in range for any chain
    Certificate.decode(SAMPLES[CERT_CENTRAL].encode(), n_links=1)
    with pytest.raises(
        ProtocolError, match=r"^Control\.neighbours_missing\[1\]: expected link index in \[0, 3\), got 3$"
    ):
        Control.decode(SAMPLES[CTRL_CERT].encode(), n_links=3)
    with pytest.raises(ProtocolError, match=r"^PlantStats\.held\[0\]: expected link index in \[0, 2\), got 2$"):
        PlantStats.decode(SAMPLES[STATS].encode(), n_links=2)
    # sizes are not link counts any more (a link may have any n_x): the context check leaves them
    # to check_dims against the system (below)
    PlantTruth.decode(SAMPLES[TRUTH].encode(), n_links=4)
    PlantStats.decode(SAMPLES[STATS].encode(), n_links=4)
    PlantTruth.decode(SAMPLES[TRUTH].encode(), n_links=3)


# --------------------------------------------------------------------------
# Sizes against the run's system: check_dims with system_dims
# --------------------------------------------------------------------------


def _mixed_system():
    """Agent 0: n_x = 2, one output, one input; agent 1: n_x = 3, two outputs, two inputs, two vertices.

    Couplings 0 -> 1 and 1 -> 0: agent 0's neighbour stack is p = 3 wide, agent 1's p = 2.
    """
    from rdlmpc.plant.system import Agent, Coupling, System

    a = Agent(name="small", A=np.eye(2), B=[[0.0], [1.0]], C=[[1.0, 0.0]], u_max=1.0, x0=[0.0, 0.0])
    b = Agent(
        name="big",
        A=[np.eye(3), 0.5 * np.eye(3)],
        B=np.ones((3, 2)),
        C=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        u_max=[1.0, 2.0],
        x0=[0.0, 0.0, 0.0],
    )
    return System(
        agents=(a, b), couplings=(Coupling("small", "big", np.ones((3, 2))), Coupling("big", "small", np.ones((2, 3))))
    )


def _est(link: int, n: int, ny: int, H: int = 0) -> Estimate:
    return Estimate(
        run=RUN,
        k=0,
        link=link,
        x_prior=np.zeros(n),
        innovation=np.zeros(ny),
        sigma=np.eye(n),
        q_lmax=NAN,
        plan=np.zeros((H, n)),
        pi=np.zeros((n, n)),
    )


def _cert(link: int, n: int, m: int, p: int) -> Certificate:
    return Certificate(
        run=RUN,
        k=0,
        link=link,
        gamma=1.0,
        Q=np.eye(n),
        F=np.zeros((m, n)),
        K=np.zeros((m, p)),
        lmi_names=[],
        containment_multiplier=0.0,
    )


def _ctrl_cert(link: int, n: int, m: int, p: int) -> Control:
    """A Control with a certificate part of the shapes ``n``, ``p``."""
    return Control(
        run=RUN,
        k=0,
        link=link,
        u=np.zeros(m),
        status="optimal",
        step_time=0.0,
        plan=np.zeros((0, m)),
        certificate=0,
        alpha=0.1,
        beta=1.0,
        x_hat=np.zeros(n),
        z_hat=np.zeros(p),
        error_shape=np.zeros((n, n)),
    )


def test_system_dims_per_agent_and_whole():
    system = _mixed_system()
    dims = system_dims(system)
    assert dims(_est(0, 2, 1)) == {"n": 2, "ny": 1, "m": 1, "p": 3}
    assert dims(_est(1, 3, 2)) == {"n": 3, "ny": 2, "m": 2, "p": 2}
    assert dims(_cert(-1, 5, 3, 0)) == {"n": 5, "m": 3, "p": 0}  # the central controller's certificate
    truth = PlantTruth(run=RUN, k=0, x=np.zeros(5), weights=np.full(3, 0.5), w=np.zeros(5), v_noise=np.zeros(3), t=0.0)
    assert dims(truth) == {"X": 5, "U": 3, "Y": 3, "W": 3}
    assert (system.n_states, system.n_inputs, system.n_outputs, system.n_weights) == (5, 3, 3, 3)


def test_check_dims_accepts_the_right_sizes():
    dims = system_dims(_mixed_system())
    good = [
        _est(0, 2, 1, H=4),
        _est(1, 3, 2),
        _est(1, 3, 2, H=5),
        Measurement(run=RUN, k=0, link=0, y=[0.1], t=0.0),
        Measurement(run=RUN, k=0, link=1, y=[0.1, 0.2], t=0.0),
        Control(run=RUN, k=0, link=1, u=[0.0, 1.0], status="", step_time=0.0, plan=np.zeros((0, 2))),
        _cert(0, 2, 1, 3),
        _cert(1, 3, 2, 2),
        _cert(-1, 5, 3, 0),
        _ctrl_cert(0, 2, 1, 3),
        _ctrl_cert(1, 3, 2, 2),
        _ctrl_cert(1, 0, 2, 0),  # no arrays in the part (C-MPC's links)
        PlantTruth(run=RUN, k=0, x=np.zeros(5), weights=[1.0, 0.5, 0.5], w=np.zeros(5), v_noise=np.zeros(3), t=0.0),
        PlantStats(
            run=RUN,
            k=0,
            u_applied=np.zeros(3),
            held=[],
            zeroed=[],
            planned=(),
            deadline_misses_total=0,
            tick_wall=0.0,
            stage_cost=0.0,
        ),
        SAMPLES[HB],
        SAMPLES[EV],  # no sizes at all
    ]
    for msg in good:
        assert msg.check_dims(dims(msg)) is msg


@pytest.mark.parametrize(
    "make, expected",
    [
        # an Estimate well-formed on its own, but sized for the other agent: named by its field
        (lambda: _est(1, 2, 1), "Estimate.x_prior: expected n = 3 for this system, got 2"),
        (lambda: _est(0, 3, 2, H=2), "Estimate.x_prior: expected n = 2 for this system, got 3"),
        (lambda: _est(1, 3, 1), "Estimate.innovation: expected ny = 2 for this system, got 1"),
        (
            lambda: Measurement(run=RUN, k=0, link=0, y=[0.1, 0.2], t=0.0),
            "Measurement.y: expected ny = 1 for this system, got 2",
        ),
        (
            lambda: Control(run=RUN, k=0, link=1, u=[0.0], status="", step_time=0.0, plan=np.zeros((0, 1))),
            "Control.u: expected m = 2 for this system, got 1",
        ),
        (lambda: _cert(0, 2, 1, 2), "Certificate.K: expected p = 3 for this system, got 2"),
        (lambda: _cert(-1, 2, 1, 0), "Certificate.Q: expected n = 5 for this system, got 2"),
        (lambda: _ctrl_cert(1, 2, 2, 2), "Control.x_hat: expected n = 3 for this system, got 2"),
        (lambda: _ctrl_cert(0, 2, 1, 2), "Control.z_hat: expected p = 3 for this system, got 2"),
        (
            lambda: PlantTruth(
                run=RUN, k=0, x=np.zeros(6), weights=[1.0, 0.5, 0.5], w=np.zeros(6), v_noise=np.zeros(3), t=0.0
            ),
            "PlantTruth.x: expected X = 5 for this system, got 6",
        ),
        (
            lambda: PlantTruth(
                run=RUN, k=0, x=np.zeros(5), weights=[1.0, 1.0], w=np.zeros(5), v_noise=np.zeros(3), t=0.0
            ),
            "PlantTruth.weights: expected W = 3 for this system, got 2",
        ),
        (
            lambda: PlantTruth(
                run=RUN, k=0, x=np.zeros(5), weights=[1.0, 0.5, 0.5], w=np.zeros(5), v_noise=np.zeros(2), t=0.0
            ),
            "PlantTruth.v_noise: expected Y = 3 for this system, got 2",
        ),
        (
            lambda: PlantStats(
                run=RUN,
                k=0,
                u_applied=np.zeros(2),
                held=[],
                zeroed=[],
                planned=(),
                deadline_misses_total=0,
                tick_wall=0.0,
                stage_cost=0.0,
            ),
            "PlantStats.u_applied: expected U = 3 for this system, got 2",
        ),
    ],
    ids=[
        "est-n",
        "est-n-plan",
        "est-ny",
        "meas-ny",
        "ctrl-m",
        "cert-p",
        "cert-central",
        "ctrl-cert-n",
        "ctrl-cert-p",
        "truth-X",
        "truth-W",
        "truth-Y",
        "stats-U",
    ],
)
def test_check_dims_rejects_the_wrong_sizes(make, expected):
    msg = make()
    dims = system_dims(_mixed_system())
    with pytest.raises(ProtocolError) as info:
        msg.check_dims(dims(msg))
    assert str(info.value) == expected
    assert expected.startswith(info.value.field + ": ")
    # the same after a round trip through the wire (what a receiver does)
    with pytest.raises(ProtocolError, match=f"^{re.escape(expected)}$"):
        back = decode_any(msg.encode(), run=RUN, n_links=2)
        back.check_dims(dims(back))


def test_check_dims_on_the_chain():
    """The paper's chain: the samples are a 3-link chain's; a 4-link chain rejects the truth by size."""
    from rdlmpc.plant.model import ChainSpec

    three = system_dims(ChainSpec().system())
    for idx in (MEAS, EST, CTRL, CTRL_CERT, CERT, TRUTH, STATS):
        msg = SAMPLES[idx]
        if isinstance(msg, Control):
            continue  # that sample carries 3 inputs for one link: not chain-sized
        assert msg.check_dims(three(msg)) is msg
    with pytest.raises(ProtocolError, match=r"^Control\.u: expected m = 1 for this system, got 3$"):
        SAMPLES[CTRL].check_dims(three(SAMPLES[CTRL]))
    four = system_dims(ChainSpec(n_links=4).system())
    truth = PlantTruth.decode(SAMPLES[TRUTH].encode(), n_links=4)  # the link-context check passes...
    with pytest.raises(ProtocolError, match=r"^PlantTruth\.x: expected X = 8 for this system, got 6$"):
        truth.check_dims(four(truth))  # ...the size check does not
    with pytest.raises(ProtocolError, match=r"^PlantStats\.u_applied: expected U = 4 for this system, got 3$"):
        SAMPLES[STATS].check_dims(four(SAMPLES[STATS]))
    # a link's estimate with a 3-state x for a 2-state link
    with pytest.raises(ProtocolError, match=r"^Estimate\.x_prior: expected n = 2 for this system, got 3$"):
        _est(1, 3, 1).check_dims(three(_est(1, 3, 1)))


@pytest.mark.parametrize(
    "data, expected",
    [
        (b"", r"^Estimate: malformed msgpack \(\w+\)$"),
        (b"\xc1", r"^Estimate: malformed msgpack \(\w+\)$"),
        (b"\x81\xa1", r"^Estimate: malformed msgpack \(\w+\)$"),
        (msgpack.packb({"a": 1}) + b"\x00", r"^Estimate: malformed msgpack \(\w+\)$"),
        (b"\xa2\xff\xfe", r"^Estimate: malformed msgpack \(\w+\)$"),  # invalid utf-8
        (msgpack.packb({1: 2}), r"^Estimate: malformed msgpack \(\w+\)$"),  # int map key
        (msgpack.packb([1, 2]), r"^Estimate: expected a map, got array$"),
        (msgpack.packb(3), r"^Estimate: expected a map, got int$"),
        ("text", r"^Estimate: expected bytes, got str$"),
    ],
)
def test_malformed(data, expected):
    with pytest.raises(ProtocolError, match=expected):
        Estimate.decode(data)  # type: ignore[arg-type]


def test_decode_any_unknown_schema():
    with pytest.raises(ProtocolError, match=r"^Message\.schema: unknown schema 'rdlmpc\.Nope'$"):
        decode_any(repack({"schema": "rdlmpc.Nope", "v": 1}))
    with pytest.raises(ProtocolError, match=r"^Message\.schema: missing field$"):
        decode_any(repack({"v": 1}))
    with pytest.raises(ProtocolError, match=r"^schema: unknown schema 'x'$"):
        by_schema("x")


def test_construction_validates_like_decode():
    with pytest.raises(ProtocolError, match=r"^Estimate\.sigma: expected shape \(2, 2\), got \(2,\)$"):
        Estimate(
            run=RUN,
            k=0,
            link=0,
            x_prior=[0.0, 0.0],
            innovation=[0.0],
            sigma=np.zeros(2),
            q_lmax=1.0,
            plan=[],
            pi=np.zeros((2, 2)),
        )
    with pytest.raises(ProtocolError, match=r"^Control\.u: expected a float array, got dtype <U1$"):
        Control(run=RUN, k=0, link=0, u=np.array(["a"]), status="", step_time=0.0, plan=np.zeros((0, 1)))
    with pytest.raises(ProtocolError, match=r"^Control\.u: expected a float array, got dtype bool$"):
        Control(run=RUN, k=0, link=0, u=np.array([True]), status="", step_time=0.0, plan=np.zeros((0, 1)))


def test_reserved_field_names():
    import dataclasses

    with pytest.raises(TypeError, match="reserved"):

        @dataclasses.dataclass(frozen=True, eq=False)
        class Bad(Message):  # noqa: F841
            v: int = 0


# --------------------------------------------------------------------------
# JSON view and JSON Schema
# --------------------------------------------------------------------------


def validate(instance: Any, schema: dict, path: str = "$") -> None:
    """Minimal JSON Schema validator for the keywords json_schema() emits."""
    if "const" in schema:
        assert instance == schema["const"], path
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        ok = {
            "object": isinstance(instance, dict),
            "array": isinstance(instance, list),
            "string": isinstance(instance, str),
            "integer": isinstance(instance, int) and not isinstance(instance, bool),
            "number": isinstance(instance, (int, float)) and not isinstance(instance, bool),
            "boolean": isinstance(instance, bool),
            "null": instance is None,
        }
        assert any(ok[t] for t in types), (path, types, instance)
    if "minimum" in schema and isinstance(instance, (int, float)):
        assert instance >= schema["minimum"], path
    if "pattern" in schema:
        assert re.search(schema["pattern"], instance), path
    if isinstance(instance, list):
        assert len(instance) >= schema.get("minItems", 0), path
        assert len(instance) <= schema.get("maxItems", len(instance)), path
        if schema.get("uniqueItems"):
            assert len(set(map(json.dumps, instance))) == len(instance), path
        for i, item in enumerate(instance):
            validate(item, schema.get("items", {}), f"{path}[{i}]")
    if isinstance(instance, dict):
        props = schema.get("properties", {})
        for name in schema.get("required", []):
            assert name in instance, (path, name)
        for name, value in instance.items():
            if name in props:
                validate(value, props[name], f"{path}.{name}")
            elif schema.get("additionalProperties") is False:
                raise AssertionError(f"{path}.{name} not allowed")
            elif isinstance(schema.get("additionalProperties"), dict):
                validate(value, schema["additionalProperties"], f"{path}.{name}")
        if "propertyNames" in schema:
            for name in instance:
                assert len(name) >= schema["propertyNames"].get("minLength", 0)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_json_schema_lists_every_field(cls):
    for view in (False, True):
        schema = cls.json_schema(view=view)
        text = json.dumps(schema, allow_nan=False)
        assert json.loads(text) == schema
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["title"] == cls.SCHEMA
        assert schema["type"] == "object" and schema["additionalProperties"] is False
        names = ["schema", "v", *field_names(cls)]
        assert list(schema["properties"]) == names
        assert schema["required"] == names
        for name in field_names(cls):
            assert schema["properties"][name].get("description"), name


def test_json_schema_nan_fields_are_nullable_in_view_only():
    p = Estimate.json_schema()["properties"]
    pv = Estimate.json_schema(view=True)["properties"]
    assert p["q_lmax"]["type"] == "number" and pv["q_lmax"]["type"] == ["number", "null"]
    assert pv["x_prior"]["items"]["type"] == "number"
    # symbolic sizes (n_x of the sending agent) carry no fixed length; a fixed one does
    assert "minItems" not in p["sigma"] and p["sigma"]["description"].endswith("shape (n, n)")
    from rdlmpc.protocol.fields import ArraySpec

    fixed = ArraySpec((2, 2)).schema(False)
    assert fixed["minItems"] == fixed["maxItems"] == 2
    assert fixed["items"]["minItems"] == fixed["items"]["maxItems"] == 2


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_payload_and_view_follow_their_schemas(msg: Message):
    cls = type(msg)
    payload = payload_of(msg)
    # NaN travels in msgpack but is not JSON: check the payload schema on the
    # finite samples and the view schema on all of them
    view = msg.to_json_dict()
    text = json.dumps(view, allow_nan=False)  # strict JSON: NaN written as null
    validate(json.loads(text), cls.json_schema(view=True))
    if not any(isinstance(v, float) and math.isnan(v) for v in _floats(payload)):
        validate(payload, cls.json_schema())


def _floats(obj: Any):
    if isinstance(obj, float):
        yield obj
    elif isinstance(obj, list):
        for x in obj:
            yield from _floats(x)
    elif isinstance(obj, dict):
        for x in obj.values():
            yield from _floats(x)


def test_json_view_nan_is_null():
    view = SAMPLES[CERT_CENTRAL].to_json_dict()
    assert view["containment_multiplier"] is None
    assert view["K"] == [[], []]
    assert SAMPLES[CTRL].to_json_dict()["margin"] is None  # no certificate part: NaN
    assert SAMPLES[EST].to_json_dict()["q_lmax"] is None
    assert SAMPLES[EST].to_json_dict()["plan"] == []


# --------------------------------------------------------------------------
# Fast paths: coerce() gives what the exact validation gives
# --------------------------------------------------------------------------

FLOAT_EDGES = [
    0.0,
    -0.0,
    1.0,
    -2.5,
    5e-324,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    1e200,
    NAN,
    math.inf,
    -math.inf,
]
ODD = [
    True,
    False,
    np.bool_(True),
    3,
    -1,
    2**63,
    -(2**63) - 1,
    np.int64(7),
    np.float32(0.5),
    np.float64(0.25),
    "a",
    "run-1",
    "a/b",
    "",
    b"x",
    None,
    {},
    {"a": 1},
    [],
    (),
    msgpack.ExtType(1, b"x"),
    1.5,
    NAN,
]


class _SubArray(np.ndarray):
    pass


def _json_ref(a: np.ndarray) -> Any:
    """ArraySpec.to_json before its fast path."""
    if a.size and not np.isfinite(a).all():
        obj = a.astype(object)
        obj[~np.isfinite(a)] = None
        return obj.tolist()
    return a.tolist()


def _typed(value: Any) -> Any:
    """Value, type and float64 bits, recursively (True and 1 differ)."""
    if isinstance(value, np.ndarray):
        return (
            "ndarray",
            value.shape,
            value.strides,
            value.dtype.str,
            value.flags.writeable,
            value.view(np.uint64).tolist(),
        )
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, [_typed(v) for v in value])
    return (type(value).__name__, bits(value))


def _outcome(fn: Callable, value: Any, dims: dict) -> Any:
    try:
        out = ("ok", _typed(fn("T.f", value, dims)))
    except ProtocolError as exc:
        out = ("error", exc.field, exc.reason)
    except Exception as exc:  # noqa: BLE001 - must match too (e.g. OverflowError)
        out = ("raised", type(exc).__name__, str(exc))
    return out, dims


def _random_array_value(rng: np.random.Generator, spec: Any) -> Any:
    """A well-formed value for `spec` most of the time, often damaged."""
    ndim = len(spec.shape)
    shape = [
        int(rng.integers(0, 4)) if rng.random() < 0.3 else (d if isinstance(d, int) else int(rng.integers(1, 4)))
        for d in spec.shape
    ]
    if rng.random() < 0.1:
        shape = [int(rng.integers(0, 4)) for _ in range(int(rng.integers(0, 4)))]
    if rng.random() < 0.05:
        shape = [20, 2] if ndim == 2 else [20]  # the hint switches at 16 elements
    a = rng.standard_normal(shape) * 10.0 ** rng.integers(-300, 300, size=shape)
    flat = a.reshape(-1)
    for _ in range(int(rng.integers(0, 3))):
        if flat.size:
            flat[rng.integers(flat.size)] = FLOAT_EDGES[rng.integers(len(FLOAT_EDGES))]
    kind = rng.integers(6)
    if kind == 0:
        dtype = ["<f8", ">f8", "<f4", "<i8", "<u2", "?", "c16", "U1", "O"][rng.integers(9)]
        with np.errstate(invalid="ignore", over="ignore"):
            return a.astype(dtype) if dtype != "U1" else a.astype(str).astype("U1")
    if kind == 1:  # non-contiguous, Fortran order, transposed, a subclass
        return [a[::2] if a.ndim else a, np.asfortranarray(a), a.T, a.view(_SubArray)][rng.integers(4)]
    lst: Any = a.tolist()
    if kind >= 3 and isinstance(lst, list):
        # damage: an odd element, a ragged or odd row, tuples, deeper nesting
        for _ in range(int(rng.integers(1, 3))):
            target = lst
            while target and rng.random() < 0.7:
                row = target[int(rng.integers(len(target)))]
                if not isinstance(row, list):
                    break
                target = row
            if not target:
                target.append(ODD[rng.integers(len(ODD))])
                continue
            i = int(rng.integers(len(target)))
            choice = rng.integers(5)
            if choice == 0:
                target[i] = ODD[rng.integers(len(ODD))]
            elif choice == 1:
                del target[i]
            elif choice == 2:
                target[i] = [target[i]] if not isinstance(target[i], list) else tuple(target[i])
            elif choice == 3:
                target.append(target[i])
            elif isinstance(target[i], float):
                target[i] = np.float64(target[i])  # a float subclass: the exact path
        if rng.random() < 0.2:
            lst = tuple(lst)
    return lst


def _random_scalar(rng: np.random.Generator) -> Any:
    pool = FLOAT_EDGES + ODD + [int(rng.integers(-5, 5)), float(rng.standard_normal())]
    return pool[rng.integers(len(pool))]


def _all_specs() -> list[Any]:
    seen: dict[str, Any] = {}
    for cls in MESSAGE_TYPES:
        for _, spec in cls._specs():
            seen.setdefault(repr(spec), spec)
    return list(seen.values())


@pytest.mark.parametrize("spec", _all_specs(), ids=repr)
def test_fast_coerce_matches_exact(spec):
    from rdlmpc.protocol.fields import ArraySpec, ListSpec, StrSpec

    rng = np.random.default_rng(len(repr(spec)))
    for _ in range(1500):
        if isinstance(spec, ArraySpec):
            value = _random_array_value(rng, spec)
        elif isinstance(spec, ListSpec) and rng.random() < 0.8:
            value = [
                _random_scalar(rng)
                if rng.random() < 0.2
                else (f"n{rng.integers(3)}" if isinstance(spec.item, StrSpec) else int(rng.integers(-2, 4)))
                for _ in range(int(rng.integers(0, 4)))
            ]
            value = tuple(value) if rng.random() < 0.2 else value
        else:
            value = _random_scalar(rng)
        dims = {s: int(rng.integers(0, 4)) for s in ("n", "m", "p", "L", "N") if rng.random() < 0.4}
        fast = _outcome(spec.coerce, value, dict(dims))
        exact = _outcome(spec._coerce_exact, value, dict(dims))
        assert fast == exact, (value, dims)


def test_fast_checks_match_numpy():
    """Estimate's symmetry test and Certificate's NaN test equal the numpy formulas; a NaN-capable array's
    JSON view keeps the bits."""
    rng = np.random.default_rng(1)
    for _ in range(3000):
        s = rng.standard_normal((2, 2)) * 10.0 ** rng.integers(-300, 300, size=(2, 2))
        if rng.random() < 0.5:  # symmetric up to a few ulps, or exactly
            s[1, 0] = s[0, 1] * (1 + rng.integers(-3, 4) * 2.0**-52)
        s[rng.integers(2), rng.integers(2)] = rng.choice(
            [0.0, -0.0, 5e-324, 1.7976931348623157e308, -1.7976931348623157e308]
        )
        if not np.isfinite(s).all():
            continue
        scale = max(1.0, float(np.max(np.abs(s))))
        with np.errstate(over="ignore", invalid="ignore"):
            asym = float(np.max(np.abs(s - s.T))) > Estimate.SYM_RTOL * scale
        try:
            Estimate(
                run=RUN,
                k=0,
                link=0,
                x_prior=[0.0, 0.0],
                innovation=[0.0],
                sigma=s,
                q_lmax=0.0,
                plan=[],
                pi=np.zeros((2, 2)),
            )
            assert not asym, s
        except ProtocolError as exc:
            assert asym and str(exc) == "Estimate.sigma: expected a symmetric matrix", s
    for _ in range(2000):
        n = int(rng.integers(1, 6)) if rng.random() < 0.8 else 6  # 36 > 16: the vdot hint
        q = rng.standard_normal((n, n)) * 10.0 ** rng.integers(-300, 300, size=(n, n))
        for _ in range(int(rng.integers(0, 3))):
            q[rng.integers(n), rng.integers(n)] = rng.choice([NAN, 1.7976931348623157e308, -0.0])
        gamma = NAN if rng.random() < 0.1 else 1.0
        expected = bool(np.isnan(q).any()) or math.isnan(gamma)
        payload = dict(
            run=RUN,
            k=0,
            link=0,
            gamma=gamma,
            Q=q,
            F=np.zeros((1, n)),
            K=np.zeros((1, 0)),
            lmi_names=[],
            containment_multiplier=0.0,
        )
        try:
            Certificate(**payload)
            assert not expected
        except ProtocolError as exc:
            assert expected and exc.reason in ("expected a finite value, got NaN", "expected finite values, got NaN")
        view = Control(
            run=RUN,
            k=0,
            link=0,
            u=[0.0],
            status="",
            step_time=0.0,
            plan=np.zeros((0, 1)),
            x_hat=np.zeros(n),
            error_shape=q,
        ).to_json_dict()["error_shape"]
        assert bits(view) == bits(_json_ref(q))


# --------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------

EXPECTED_KEYS = {
    0: ("link", 0, "measurement", "rdlmpc/run-1/v1/link/0/measurement"),
    2: ("link", 1, "estimate", "rdlmpc/run-1/v1/link/1/estimate"),
    4: ("link", 2, "control", "rdlmpc/run-1/v1/link/2/control"),
    6: ("link", 2, "certificate", "rdlmpc/run-1/v1/link/2/certificate"),
    7: ("central", -1, "certificate", "rdlmpc/run-1/v1/central/certificate"),
    8: ("plant", None, "truth", "rdlmpc/run-1/v1/plant/truth"),
    9: ("plant", None, "stats", "rdlmpc/run-1/v1/plant/stats"),
    10: ("link", 0, "heartbeat", "rdlmpc/run-1/v1/link/0/heartbeat"),
    11: ("plant", None, "heartbeat", "rdlmpc/run-1/v1/plant/heartbeat"),
    12: ("node", None, "heartbeat", "rdlmpc/run-1/v1/node/recorder/heartbeat"),
    13: ("central", -1, "heartbeat", "rdlmpc/run-1/v1/central/heartbeat"),
    14: ("node", None, "events", "rdlmpc/run-1/v1/node/agent-3/events"),
    17: ("node", None, "log", "rdlmpc/run-1/v1/node/plant/log"),
}


@pytest.mark.parametrize("idx", sorted(EXPECTED_KEYS))
def test_keys_round_trip(idx):
    msg = SAMPLES[idx]
    kind, link, topic, key = EXPECTED_KEYS[idx]
    assert keys.key_for(msg) == key
    info = keys.parse_key(key, run=RUN)
    assert info == (RUN, kind, link, topic)
    assert (info.run, info.kind, info.link, info.topic) == (RUN, kind, link, topic)
    assert keys.message_type_for_key(key) is type(msg)


def test_every_sample_key_parses():
    for msg in SAMPLES:
        key = keys.key_for(msg)
        assert key.startswith(keys.run_prefix(RUN) + "/")
        assert keys.message_type_for_key(key) is type(msg)


def test_key_helpers():
    assert keys.run_prefix(RUN) == "rdlmpc/run-1/v1"
    assert keys.all_keys(RUN) == "rdlmpc/run-1/v1/**"
    assert keys.alive_key(RUN, "agent-2") == "@rdlmpc_lv/run-1/agent-2"
    assert keys.alive_all(RUN) == "@rdlmpc_lv/run-1/*"
    assert keys.link_wildcard(RUN, "estimate") == "rdlmpc/run-1/v1/link/*/estimate"
    assert keys.parse_key("@rdlmpc_lv/run-1/agent-2") == (RUN, "alive", 2, "alive")
    assert keys.parse_key("@rdlmpc_lv/run-1/recorder") == (RUN, "alive", None, "alive")
    assert keys.key_node("@rdlmpc_lv/run-1/recorder") == "recorder"
    assert keys.key_node("rdlmpc/run-1/v1/link/4/heartbeat") == "agent-4"
    assert keys.key_node("rdlmpc/run-1/v1/plant/heartbeat") == "plant"
    assert keys.key_node("rdlmpc/run-1/v1/node/recorder/heartbeat") == "recorder"
    assert keys.key_node(keys.log_key(RUN, "agent-2")) == "agent-2"
    assert keys.key_node("rdlmpc/run-1/v1/link/4/estimate") is None
    assert keys.message_type_for_key("@rdlmpc_lv/run-1/plant") is None
    assert keys.heartbeat_key(RUN, "agent-01") == "rdlmpc/run-1/v1/node/agent-01/heartbeat"


def test_foreign_run_and_version_rejected():
    key = keys.key_for(SAMPLES[EST])
    with pytest.raises(ProtocolError, match=r"^key\.run: expected run 'other', got 'run-1'$"):
        keys.parse_key(key, run="other")
    with pytest.raises(ProtocolError, match=r"^key: unsupported version chunk 'v2'"):
        keys.parse_key("rdlmpc/run-1/v2/link/1/estimate")
    with pytest.raises(ProtocolError, match=r"^key: not an rdlmpc key"):
        keys.parse_key("other/run-1/v1/link/1/estimate")


@pytest.mark.parametrize(
    "key",
    [
        "rdlmpc/run-1/v1",
        "rdlmpc/run-1/v1/link/01/estimate",
        "rdlmpc/run-1/v1/link/-1/estimate",
        "rdlmpc/run-1/v1/link/x/estimate",
        "rdlmpc/run-1/v1/link/1/truth",
        "rdlmpc/run-1/v1/link/1/estimate/extra",
        "rdlmpc/run-1/v1/plant/estimate",
        "rdlmpc/run-1/v1/central/control",
        "rdlmpc/run-1/v1/events/x",
        "rdlmpc/run-1/v1/alive/a*b",
        "rdlmpc/run-1/v1/link/*/estimate",
        "rdlmpc/r*/v1/events",
        "rdlmpc/**",
    ],
)
def test_bad_keys_rejected(key):
    with pytest.raises(ProtocolError):
        keys.parse_key(key)


@pytest.mark.parametrize("run", ["a/b", "a*", "$*", "a#b", "a?", "a b", "a\tb", "", "x" * 65, "ü", "a\n"])
def test_bad_run_ids_rejected(run):
    with pytest.raises(ProtocolError, match=r"^run: "):
        keys.run_prefix(run)
    with pytest.raises(ProtocolError):
        Measurement(run=run, k=0, link=0, y=[0.0], t=0.0)


def test_good_run_ids():
    for run in ["a", "x" * 64, "t0123abcdef", "A-b_c"]:
        assert keys.parse_key(keys.all_keys(run)[:-3] + "/node/plant/events").run == run


# --------------------------------------------------------------------------
# Fuzzing: nothing but ProtocolError escapes a decoder
# --------------------------------------------------------------------------

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

DECODERS = [t.decode for t in MESSAGE_TYPES] + [decode_any]
#: Examples per fuzzer: 1,000 by default (the suite's budget; tests/test_reliability.py adds 10,000
#: seeded payloads per type); ``RDLMPC_FUZZ_EXAMPLES=10000`` (or more) for a thorough run before a
#: release. Derandomized, so a given count always tries the same inputs.
FUZZ_EXAMPLES = int(os.environ.get("RDLMPC_FUZZ_EXAMPLES", "1000"))
FUZZ = settings(
    max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True, database=None
)

leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8)
)
values = st.recursive(
    leaf,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


def _only_protocol_errors(data: bytes, decoders=DECODERS) -> None:
    for decode in decoders:
        try:
            decode(data)
        except ProtocolError:
            pass


@FUZZ
@given(st.binary(max_size=256))
def test_fuzz_random_bytes(data):
    _only_protocol_errors(data)


@FUZZ
@given(st.integers(0, len(SAMPLES) - 1), st.data())
def test_fuzz_mutated_payloads(idx, data):
    msg = SAMPLES[idx]
    payload = payload_of(msg)
    how = data.draw(st.sampled_from(["set", "del", "add", "flip", "cut", "nest"]))
    names = sorted(payload)
    if how == "set":
        payload[data.draw(st.sampled_from(names))] = data.draw(values)
    elif how == "del":
        del payload[data.draw(st.sampled_from(names))]
    elif how == "add":
        payload[data.draw(st.text(max_size=6))] = data.draw(values)
    elif how == "nest":  # mutate one element inside an array field
        arrays = [n for n in names if isinstance(payload[n], list) and payload[n]]
        if arrays:
            name = data.draw(st.sampled_from(arrays))
            i = data.draw(st.integers(0, len(payload[name]) - 1))
            payload[name][i] = data.draw(values)
    raw = repack(payload)
    if how == "flip" and raw:
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw = raw[:pos] + bytes([raw[pos] ^ data.draw(st.integers(1, 255))]) + raw[pos + 1 :]
    elif how == "cut":
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    _only_protocol_errors(raw, [type(msg).decode, decode_any])
    # and with context given
    try:
        decode_any(raw, run=RUN, n_links=3)
    except ProtocolError:
        pass


def test_an_estimate_converts_to_the_agents_outgoing_and_back_at_one_point() -> None:
    """Every field of the agent's Outgoing is an Estimate field (the run and link aside), and the
    round trip through :func:`outgoing` / :func:`estimate_message` is bit-exact."""
    from dataclasses import fields

    from rdlmpc.agents.agent import Outgoing
    from rdlmpc.agents.outbox import estimate_message, outgoing

    est = SAMPLES[EST]
    assert {f.name for f in fields(Outgoing)} == {f.name for f in fields(Estimate)} - {"run", "link"}
    out = outgoing(est)
    back = estimate_message(est.run, est.link, out)
    assert back == est and bits(back.to_json_dict()) == bits(est.to_json_dict())
    # no copy per tick: the agent reads the message's own arrays, which nothing can write to
    for f in fields(Outgoing):
        value = getattr(out, f.name)
        if isinstance(value, np.ndarray):
            assert value is getattr(est, f.name) and not value.flags.writeable


# -- PlantStats version 3 (recordings before scheduled decisions) ------------------------------------------
def v3_stats(**fields: Any) -> bytes:
    payload = {
        "schema": "rdlmpc.PlantStats",
        "v": 3,
        "run": RUN,
        "k": 4,
        "u_applied": [0.5, 0.0, -0.25],
        "held": [1],
        "zeroed": [],
        "planned": [2],
        "deadline_misses_total": 2,
        "tick_wall": 0.01,
        "stage_cost": 1.5,
    }
    return msgpack.packb({**payload, **fields}, use_bin_type=True)


def test_a_version_3_plant_stats_decodes_as_version_4_with_no_link_scheduled():
    m = decode_any(v3_stats())
    assert type(m) is PlantStats and m.scheduled == () and m.planned == (2,) and m.held == (1,)
    assert msgpack.unpackb(m.encode())["v"] == 4
    with pytest.raises(ProtocolError, match=re.escape("PlantStats.scheduled: unknown field in version 3")):
        decode_any(v3_stats(scheduled=[0]))


# -- Estimate and Certificate version 2 (recordings before the model-error bound, issue 24) -----------------
def v2_of(msg: Message, *drop: str) -> bytes:
    """``msg`` as its version-2 payload: the fields version 3 added left out."""
    payload = msgpack.unpackb(msg.encode(), raw=False)
    return msgpack.packb({**{k: v for k, v in payload.items() if k not in drop}, "v": 2}, use_bin_type=True)


def test_a_version_2_estimate_decodes_with_no_model_error_and_a_version_2_certificate_with_none_recorded():
    est = SAMPLES[EST]
    m = decode_any(v2_of(est, "pi"))
    assert type(m) is Estimate and m.pi.shape == (2, 2) and not m.pi.any() and bits(m.sigma) == bits(est.sigma)
    with pytest.raises(ProtocolError, match=re.escape("Estimate.pi: unknown field in version 2")):
        decode_any(v2_of(est))
    from rdlmpc.agents.base import RATE_SOLVER
    from rdlmpc.protocol.legacy import LegacyCertificate, legacy_certificate

    cert = SAMPLES[CERT].joined(SAMPLES[CTRL_CERT])  # the whole certificate, as version 3 sent it every tick
    old = LegacyCertificate(
        run=RUN,
        k=7,
        link=2,
        step_time=0.02,
        neighbours_missing=[1],
        **{f.name: getattr(cert, f.name) for f in dataclasses.fields(cert) if f.metadata["rate"] != RATE_SOLVER},
    )
    c = legacy_certificate(v2_of(old, "error_shape", "containment_multiplier"))
    assert type(c) is LegacyCertificate and c.error_shape.shape == (2, 2) and np.isnan(c.error_shape).all()
    assert math.isnan(c.containment_multiplier) and bits(c.Q) == bits(cert.Q)
    with pytest.raises(ProtocolError, match=re.escape("Certificate.error_shape: unknown field in version 2")):
        legacy_certificate(v2_of(old, "containment_multiplier"))
    # a node takes no old certificate: only a recording's reader does (protocol/legacy.py)
    with pytest.raises(ProtocolError, match=re.escape("Certificate.v: unsupported version 3, expected 4")):
        decode_any(old.encode())
    assert legacy_certificate(old.encode()) == old


# -- RunEvent version 1 (old recordings) -------------------------------------------------------
#: A version-1 RunEvent as the transport wrote it before the counters had their own field
#: (git show 8d932cb^:protocol/transport.py): no ``counters`` key, and a ``stopped`` event's
#: counters as sorted JSON in its detail.
V1_COUNTERS = {"rejected": 0, "sent.Control": 30, "sent.RunEvent": 1}


def v1_event(**fields: Any) -> bytes:
    payload = {
        "schema": "rdlmpc.RunEvent",
        "v": 1,
        "run": RUN,
        "k": 30,
        "node": "agent-0",
        "event": "stopped",
        "detail": json.dumps(V1_COUNTERS, sort_keys=True),
    }
    return msgpack.packb({**payload, **fields}, use_bin_type=True)


def test_a_version_1_run_event_decodes_as_version_2_with_its_counters_parsed_once():
    m = decode_any(v1_event())
    assert type(m) is RunEvent and m.counters == V1_COUNTERS and m.detail == ""
    assert m.sent() == {"Control": 30, "RunEvent": 1}
    assert RunEvent.decode(v1_event()) == m  # the same upgrade point for a typed decode
    assert msgpack.unpackb(m.encode())["v"] == 2  # re-encoded in today's version
    other = decode_any(v1_event(event="died", detail="{exit code 3}"))  # other events: free text as it was
    assert other.detail == "{exit code 3}" and other.counters == {}
    assert decode_any(v1_event(detail="")).counters == {}  # a stopped event without counters


@pytest.mark.parametrize(
    "fields, expected",
    [
        ({"detail": '{"sent.Control": 3'}, "RunEvent.detail: version 1 counters are not valid JSON ("),
        ({"detail": '{"sent.Control": 3.5}'}, "RunEvent.detail['sent.Control']: expected int, got float"),
        ({"detail": '{"sent.Control": -1}'}, "RunEvent.detail['sent.Control']: expected >= 0, got -1"),
        ({"detail": '{"sent.Control": true}'}, "RunEvent.detail['sent.Control']: expected int, got bool"),
        ({"detail": "{" * 100_000}, "RunEvent.detail: version 1 counters are not valid JSON ("),
        ({"counters": {}}, "RunEvent.counters: unknown field in version 1"),
        ({"detail": 7}, "RunEvent.detail: expected str, got int"),
        ({"extra": 1}, "RunEvent.extra: unknown field"),
        ({"v": 0}, "RunEvent.v: unsupported version 0, expected 2"),
    ],
)
def test_a_malformed_version_1_run_event_is_one_line_naming_the_field(fields, expected):
    with pytest.raises(ProtocolError) as info:
        decode_any(v1_event(**fields))
    assert str(info.value).startswith(expected) and "\n" not in str(info.value)
