"""MCAP recording and reading: bit-exact, readable by the official reader, survives SIGKILL."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.keys import key_for
from rdlmpc.protocol.mcaplog import McapRecorder
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.mcapview import LOG_CHANNEL_TOPIC, LOG_SCHEMA, REJECTED_TOPIC, view_topic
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
)
from rdlmpc.protocol.plugplay import TopologyApplied, TopologyDecision, TopologyReport, TopologyRequest
from rdlmpc.protocol.wire import Message

RUN = "rec-1"
N = 3
NAN = float("nan")
META = {"config": {"n_links": str(N), "preset": "test"}, "versions": {"rdlmpc": "0.1.0"}}


def tick_messages(k: int, rng: np.random.Generator) -> list[Message]:
    """One tick's worth of every message type (NaN where allowed, tricky bits)."""

    def a(*shape: int) -> np.ndarray:
        x = rng.standard_normal(shape) * 10.0 ** rng.integers(-30, 30, size=shape)
        if x.size:
            x.reshape(-1)[0] = [0.1, -0.0, 5e-324, 1 / 3][k % 4]
        return x

    out: list[Message] = []
    for i in range(N):
        s = a(2, 2)
        out += [
            Measurement(run=RUN, k=k, link=i, y=a(1), t=0.01 * k),
            Estimate(
                run=RUN,
                k=k,
                link=i,
                x_prior=a(2),
                innovation=a(1),
                sigma=s @ s.T,
                q_lmax=NAN if k % 3 == 0 else float(rng.random()),
                plan=a(k % 4, 2),
                pi=np.zeros((2, 2)),
            ),
            Control(
                run=RUN,
                k=k,
                link=i,
                u=a(1),
                status="none" if k == 0 else "optimal",
                step_time=2e-3,
                plan=np.zeros((0, 1)),
                certificate=-1 if k == 0 else 1,
                alpha=NAN if k == 0 else 0.1,
                beta=0.2,
                fallback=k == 0,
                solver_status="optimal",
                lmi_min_eig=a(2),
                solve_time=1e-3,
                detail="",
                neighbours_missing=[j for j in (i - 1, i + 1) if 0 <= j < N][: k % 2],
                applied="none" if k == 0 else "qp",
                margin=NAN if k == 0 else 1e-4,
                x_hat=a(2),
                z_hat=a(2),
                chi2=9.21,
                error_shape=a(2, 2),
            ),
            Certificate(
                run=RUN,
                k=k,
                link=i,
                gamma=2.0,
                Q=a(2, 2),
                F=a(1, 2),
                K=a(1, 2),
                lmi_names=["lyap", "cost"],
                containment_multiplier=0.5,
            ),
            Heartbeat(run=RUN, k=k, node=f"agent-{i}", seq=k, wall=1.7e9 + k, stats={"rejected": k}),
            Plan(run=RUN, k=k, link=i, iteration=1, plan=a(3, 2), terminal_weight=a(2, 2)),
        ]
    out += [
        PlantTruth(run=RUN, k=k, x=a(2 * N), weights=a(2 * N), w=a(2 * N), v_noise=a(N), t=0.01 * k),
        PlantStats(
            run=RUN,
            k=k,
            u_applied=a(N),
            held=[k % N] if k % 5 == 0 else [],
            zeroed=[],
            planned=(),
            deadline_misses_total=k // 5,
            tick_wall=1e-3,
            stage_cost=float(k),
        ),
        Certificate(
            run=RUN,
            k=k,
            link=-1,
            gamma=1.0,
            Q=a(2 * N, 2 * N),
            F=a(N, 2 * N),
            K=np.zeros((N, 0)),
            lmi_names=["lyap"],
            containment_multiplier=0.0,
        ),
        Heartbeat(run=RUN, k=k, node="recorder", seq=k, wall=0.0, stats={}),
        RunEvent(run=RUN, k=k, node="plant", event="ready" if k == 0 else "tick", detail=str(k)),
        NodeLog(
            run=RUN,
            k=k,
            node="agent-1",
            level=40 if k % 2 else 30,
            logger="rdlmpc",
            text=f"tick {k}: late",
            file="agents/node.py",
            line=200 + k,
            wall=1.7e9 + k,
            dropped=0,
        ),
        # plug and play (protocol/plugplay.py): asked, decided, applied
        TopologyRequest(run=RUN, k=k, kind="leave", agent="link0", x0=np.zeros(0), source="request"),
        TopologyDecision(
            run=RUN,
            k=k,
            kind="leave",
            agent="link0",
            accepted=k % 2 == 0,
            reason=f"tick {k}",
            affected=(1,),
            certified=(1,) if k % 2 == 0 else (),
            decide_time=1e-3 * k,
            source="launcher" if k % 2 else "request",
        ),
        TopologyApplied(run=RUN, k=k, kind="leave", agent="link0", present=tuple(range(1, N))),
        TopologyReport(
            run=RUN,
            k=k,
            kind="leave",
            agent="link0",
            node="agent-1",
            redesigned=True,
            certified=k % 2 == 0,
            what="" if k % 2 == 0 else f"tick {k}",
            q_lmax=0.5,
            beta=0.1,
            capacity=1.0,
            report_time=1e-3 * k,
        ),
    ]
    return out


def stream(ticks: range, seed: int = 0) -> list[tuple[str, bytes, int]]:
    rng = np.random.default_rng(seed)
    items = []
    t = 1_000_000_000
    for k in ticks:
        for m in tick_messages(k, rng):
            t += 1000
            items.append((key_for(m), m.encode(), t))
    return items


ALL = stream(range(40))


def record(path: Path, items, **kw) -> McapRecorder:
    rec = McapRecorder(path, metadata=META, **kw)
    for key, payload, t in items:
        assert rec.write(key, payload, t) is True
    return rec


def test_every_type_present():
    seen = {by_schema(_schema_of(p)) for _, p, _ in ALL}
    assert seen == set(MESSAGE_TYPES)
    assert len(ALL) == 40 * (6 * N + 10)


def _schema_of(payload: bytes) -> str:
    import msgpack

    return msgpack.unpackb(payload)["schema"]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_round_trip_bit_exact(tmp_path, compression):
    path = tmp_path / "run.mcap"
    with record(path, ALL, compression=compression, chunk_size=16 * 1024) as rec:
        assert rec.written == len(ALL) and rec.rejected == 0
    log = read_run(path)
    assert not log.truncated and log.lost_bytes == 0 and log.undecodable == 0
    assert len(log.messages) == len(ALL)
    for (key, payload, t), (rkey, rt, msg) in zip(ALL, log.messages):
        assert (rkey, rt) == (key, t)
        assert msg.encode() == payload  # deterministic encoding => every float64 bit kept
        assert msg == type(msg).decode(payload)
    assert log.metadata["config"] == META["config"]
    assert log.metadata["versions"] == META["versions"]
    assert log.metadata["rdlmpc.recorder"]["written"] == str(len(ALL))
    for key in {k for k, _, _ in ALL}:
        n = sum(1 for k, _, _ in ALL if k == key)
        assert log.counts[key] == n and log.counts[view_topic(key)] == n
    assert len(log.of_type(PlantTruth)) == 40


def _strict_json(data: bytes):
    def no_constant(name):
        raise ValueError(f"non-JSON constant {name}")

    return json.loads(data, parse_constant=no_constant)


def test_official_reader_schemas_and_encodings(tmp_path):
    path = tmp_path / "run.mcap"
    with record(path, ALL, chunk_size=32 * 1024):
        pass
    payloads = {(k, t): p for k, p, t in ALL}
    seen_raw = seen_view = 0
    nan_nulls = 0
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        n_events = sum(1 for k, _, _ in ALL if k.endswith(("/events", "/log")))  # run events and node logs
        assert summary is not None and summary.statistics.message_count == 2 * len(ALL) + n_events
        assert len(summary.chunk_indexes) > 1
        logs = []
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            if channel.topic == LOG_CHANNEL_TOPIC:  # run events and node logs as foxglove.Log
                assert schema.name == "foxglove.Log" and _strict_json(schema.data) == LOG_SCHEMA
                logs.append(_strict_json(message.data))
                continue
            if channel.message_encoding == "json":
                key = channel.metadata["view_of"]
                assert channel.topic == view_topic(key) and "rdlmpc/" not in channel.topic  # no run id
                assert channel.message_encoding == "json"
                cls = by_schema(schema.name.removesuffix(".json"))
                assert schema.name == cls.SCHEMA + ".json"
                assert _strict_json(schema.data) == cls.json_schema(view=True)
                view = _strict_json(message.data)
                expected = cls.decode(payloads[(key, message.log_time)]).to_json_dict()
                assert json.dumps(view, sort_keys=True) == json.dumps(expected, sort_keys=True)
                if cls is Estimate and view["q_lmax"] is None:
                    nan_nulls += 1
                seen_view += 1
            else:
                assert channel.message_encoding == "msgpack"
                assert channel.metadata == {"valid": "true"}
                cls = by_schema(schema.name)
                assert _strict_json(schema.data) == cls.json_schema()
                assert message.data == payloads[(channel.topic, message.log_time)]
                assert message.publish_time == message.log_time
                seen_raw += 1
        names = {m.name for m in reader.iter_metadata()}
    assert seen_raw == seen_view == len(ALL)
    assert nan_nulls > 0
    assert names == {"config", "versions", "rdlmpc.recorder", "rdlmpc.views"}
    assert len(logs) == n_events and logs[0]["name"] == "plant" and logs[0]["message"] == "ready: 0"
    t_first = next(t for k, _, t in ALL if k.endswith("/events"))
    assert logs[0]["level"] == 2 and logs[0]["timestamp"] == {"sec": t_first // 10**9, "nsec": t_first % 10**9}
    # a node's log record: its node, the level mapped to foxglove's (WARNING 3, ERROR 4), its text, file and line
    assert logs[1] == {
        "timestamp": {"sec": (t_first + 1000) // 10**9, "nsec": (t_first + 1000) % 10**9},
        "level": 3,
        "message": "tick 0: late",
        "name": "agent-1",
        "file": "agents/node.py",
        "line": 200,
    }
    assert logs[3]["level"] == 4 and logs[3]["message"] == "tick 1: late"


def test_lockstep_log_time_is_simulated_time_and_readers_get_receive_times(tmp_path):
    """With a sim clock (t0, Ts), log_time = t0 + k Ts exactly (integer ns: the rounding of
    k Ts * 1e9 to the nearest ns is the only approximation, < 1 ns), publish_time = receive time;
    read_run returns the receive times; a sample that does not decode gets the newest tick's time."""
    path = tmp_path / "sim.mcap"
    t0, Ts = 1_700_000_000_000_000_000, 0.1
    items = ALL[:200]
    with McapRecorder(path, metadata=META, sim_clock=(t0, Ts)) as rec:
        for key, payload, t in items:
            assert rec.write(key, payload, t)
        assert not rec.write(items[-1][0], b"\x00junk", 123)
    newest = max(decode_any(p).k for _, p, _ in items)
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.metadata.get("valid") == "false":
                assert message.log_time == t0 + round(newest * Ts * 1e9) and message.publish_time == 123
            elif channel.topic != REJECTED_TOPIC and channel.message_encoding == "msgpack":
                k = by_schema(_schema.name).decode(message.data).k
                assert message.log_time == t0 + round(k * Ts * 1e9)
    log = read_run(path)
    assert [(key, t) for key, t, _ in log.messages] == [(key, t) for key, _, t in items]


def test_truncated_file_recovers_everything_flushed(tmp_path):
    first, second = ALL[:500], ALL[500:]
    path = tmp_path / "run.mcap"
    # big chunks: without the explicit flush nothing of `first` would be on disk
    rec = record(path, first, chunk_size=64 * 1024 * 1024, flush_interval=None)
    rec.flush()
    flushed = path.stat().st_size
    for key, payload, t in second:
        rec.write(key, payload, t)
    assert path.stat().st_size == flushed  # still buffered in the open chunk
    rec.close()
    data = path.read_bytes()
    cut_dir = tmp_path / "cuts"
    cut_dir.mkdir()
    for cut in [flushed, flushed + 1, flushed + 9, (flushed + len(data)) // 2, len(data) - 8, len(data) - 1]:
        p = cut_dir / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        log = read_run(p)
        assert log.truncated, cut
        assert log.metadata["config"] == META["config"]
        got = [(k, t, m.encode()) for k, t, m in log.messages]
        assert got[: len(first)] == [(k, t, pl) for k, pl, t in first], cut
        assert got == [(k, t, pl) for k, pl, t in ALL[: len(got)]], cut
        assert 0 <= log.lost_bytes <= cut - 8
        if cut == flushed:
            assert log.lost_bytes == 0 and len(got) == len(first)


def test_any_cut_reads_a_prefix(tmp_path):
    path = tmp_path / "run.mcap"
    items = ALL[:300]
    with record(path, items, chunk_size=4 * 1024):
        pass
    data = path.read_bytes()
    expected = [(k, t, pl) for k, pl, t in items]
    previous = 0
    p = tmp_path / "cut.mcap"
    for cut in list(range(0, len(data), max(1, len(data) // 97))) + [len(data)]:
        p.write_bytes(data[:cut])
        log = read_run(p)
        got = [(k, t, m.encode()) for k, t, m in log.messages]
        assert got == expected[: len(got)]
        assert len(got) >= previous  # more file never means fewer messages
        previous = len(got)
        assert log.truncated == (cut != len(data))
    assert previous == len(items)


CHILD = r"""
import sys, time
from rdlmpc.protocol.mcaplog import McapRecorder
sys.path.insert(0, sys.argv[2])
import test_mcaplog as t
first, second = t.ALL[:400], t.ALL[400:]
rec = McapRecorder(sys.argv[1], metadata=t.META, chunk_size=64 * 1024 * 1024, flush_interval=None)
for key, payload, ts in first:
    rec.write(key, payload, ts)
rec.flush()
for key, payload, ts in second[:300]:
    rec.write(key, payload, ts)
print("flushed", flush=True)
time.sleep(60)
"""


def test_sigkill_after_flush(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), str(Path(__file__).parent)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "flushed"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    log = read_run(path)
    assert log.truncated and log.lost_bytes == 0
    got = [(k, t, m.encode()) for k, t, m in log.messages]
    assert got == [(k, t, pl) for k, pl, t in ALL[:400]]
    assert log.metadata["config"] == META["config"]
    # `rdlmpc views` makes the killed file's views: a complete copy, every flushed record with its view
    from rdlmpc.launch.cli import main

    assert main(["views", str(path)]) == 0
    copy = tmp_path / "killed.views.mcap"
    records = _file_records(copy)
    assert [(k, pt, d) for k, _lt, pt, d in records["msgpack"]] == [(k, t, pl) for k, pl, t in ALL[:400]]
    assert sum(1 for topic, *_ in records["json"] if topic not in (LOG_CHANNEL_TOPIC, REJECTED_TOPIC)) == 400
    assert read_run(copy).metadata["rdlmpc.views.source"]["truncated"] == "true"
    assert main(["views", str(path)]) == 2  # the copy exists: refused, one line


def test_undecodable_recorded_raw_and_counted(tmp_path):
    path = tmp_path / "run.mcap"
    good = ALL[:20]
    est_key = key_for(Estimate.decode(next(p for k, p, t in ALL if k.endswith("/estimate"))))
    meas = Measurement(run=RUN, k=0, link=1, y=[1.0], t=0.0)
    other_run = Measurement(run="other", k=0, link=1, y=[1.0], t=0.0)
    bad = [
        (est_key, b"\x00garbage\xc1", 10**12),  # not msgpack
        (est_key, meas.encode(), 10**12 + 1),  # valid message on the wrong key
        (key_for(meas), other_run.encode(), 10**12 + 2),  # another run
        ("some/foreign/key", b"", 10**12 + 3),  # empty payload, foreign key
    ]
    with McapRecorder(path, metadata=META, run=RUN, n_links=N) as rec:
        for key, payload, t in good:
            rec.write(key, payload, t)
        for key, payload, t in bad:
            assert rec.write(key, payload, t) is False
        assert rec.write(est_key, None, 1) is False  # type: ignore[arg-type]  # never raises
        assert rec.rejected == len(bad) and rec.written == len(good)
        assert rec.io_errors == 1
        assert rec.stats()["rejected"] == len(bad)
    log = read_run(path)
    assert log.undecodable == len(bad)
    assert log.rejected == [(k, t, p) for k, p, t in bad]
    assert len(log.messages) == len(good)
    assert log.counts[REJECTED_TOPIC] == len(bad)
    notes = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.metadata.get("valid") == "false":
                assert schema is None and channel.message_encoding == "msgpack"
            if channel.topic == REJECTED_TOPIC:
                notes.append(_strict_json(message.data))
    assert [n["key"] for n in notes] == [k for k, _, _ in bad]
    assert notes[0]["reason"].startswith("Message: malformed msgpack")
    assert notes[1]["reason"].startswith("key: expected 'rdlmpc/rec-1/v1/link/1/measurement'")
    assert notes[2]["reason"] == "Measurement.run: expected run 'rec-1', got 'other'"


def test_periodic_flush(tmp_path):
    path = tmp_path / "run.mcap"
    rec = McapRecorder(path, metadata=META, chunk_size=64 * 1024 * 1024, flush_interval=1.0)
    size0 = path.stat().st_size
    key, payload, t = ALL[0]
    rec.write(key, payload, t)
    assert not rec.maybe_flush(now=time.monotonic())  # interval not over yet
    assert path.stat().st_size == size0
    assert rec.maybe_flush(now=time.monotonic() + 1.5)
    assert path.stat().st_size > size0
    assert not rec.maybe_flush(now=time.monotonic() + 3.0)  # nothing pending
    rec.close()
    rec.close()  # idempotent
    assert len(read_run(path).messages) == 1


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="compression must be one of"):
        McapRecorder(tmp_path / "a.mcap", metadata={}, compression="brotli")
    with pytest.raises(ValueError, match=r"metadata 'x' must be a dict\[str, str\]"):
        McapRecorder(tmp_path / "b.mcap", metadata={"x": {"n": 3}})  # type: ignore[dict-item]
    (tmp_path / "empty.mcap").write_bytes(b"")
    log = read_run(tmp_path / "empty.mcap")
    assert log.truncated and not log.messages
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ProtocolError, match=r"^mcap: not an MCAP file"):
        read_run(tmp_path / "junk.mcap")


def test_nan_view_is_null(tmp_path):
    path = tmp_path / "run.mcap"
    cert = Control(
        run=RUN,
        k=0,
        link=0,
        u=[0.0],
        status="none",
        step_time=0.0,
        plan=np.zeros((0, 1)),
        alpha=NAN,
        margin=NAN,
        x_hat=np.full(2, NAN),
        error_shape=np.full((2, 2), NAN),
    )
    with McapRecorder(path, metadata={}) as rec:
        assert rec.write(key_for(cert), cert.encode(), 5)
    with open(path, "rb") as f:
        views = [_strict_json(m.data) for _, c, m in make_reader(f).iter_messages() if c.message_encoding == "json"]
    assert views[0]["alpha"] is None and views[0]["error_shape"] == [[None, None], [None, None]]
    back = read_run(path).messages[0][2]
    assert math.isnan(back.alpha) and back == cert


def test_a_version_1_recording_replays_its_run_events_counters(tmp_path):
    """A file written before RunEvent v2 (its events on plain msgpack channels, valid, the stopped
    events' counters as JSON in the detail) reads with the counters in their field, once, at decode;
    a malformed v1 detail is one undecodable sample, counted, and the rest of the file reads."""
    from mcap.writer import Writer

    from rdlmpc.launch.delivery import delivery

    def v1(node: str, detail: str) -> bytes:
        return msgpack.packb(
            {
                "schema": "rdlmpc.RunEvent",
                "v": 1,
                "run": RUN,
                "k": 2,
                "node": node,
                "event": "stopped",
                "detail": detail,
            },
            use_bin_type=True,
        )

    ctrl = Control(run=RUN, k=0, link=0, u=[0.5], status="optimal", step_time=0.01, plan=np.zeros((0, 1)))
    path = tmp_path / "v1.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        events = w.register_channel(
            key_for(RunEvent(run=RUN, k=2, node="agent-0", event="stopped", detail="")), "msgpack", 0
        )
        control = w.register_channel(key_for(ctrl), "msgpack", 0)
        w.add_message(control, 1, ctrl.encode(), 1)
        w.add_message(events, 2, v1("agent-0", json.dumps({"sent.Control": 1, "sent.RunEvent": 1})), 2)
        w.add_message(events, 3, v1("agent-1", '{"sent.Control": "one"}'), 3)  # a malformed detail
        w.finish()
    log = read_run(path)
    ((_, _, ev),) = log.of_type(RunEvent)
    assert ev.node == "agent-0" and ev.counters == {"sent.Control": 1, "sent.RunEvent": 1} and ev.detail == ""
    assert log.undecodable == 1 and len(log.messages) == 2
    with pytest.raises(ProtocolError, match=r"^RunEvent\.detail\['sent\.Control'\]: expected int, got str$"):
        decode_any(log.rejected[0][2])
    assert delivery(log) == ({"Control": 1, "RunEvent": 1}, {"Control": 1, "RunEvent": 1}, ("agent-0",))


# -- the raw path and the close-time views (issue 15) ------------------------------------------


def _file_records(path: Path) -> dict[str, list[tuple[str, int, int, bytes]]]:
    """Every record of a finished file by kind: raw (msgpack), json (views, /log, /rejected)."""
    out: dict[str, list[tuple[str, int, int, bytes]]] = {"msgpack": [], "json": []}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
            out[ch.message_encoding].append((ch.topic, m.log_time, m.publish_time, bytes(m.data)))
    return out


def test_the_appender_writes_the_bytes_of_mcaps_add_message(tmp_path, monkeypatch):
    """The raw path's message records (mcaplog._Appender) are byte for byte what mcap's Writer.add_message
    writes, chunk boundaries, message indexes and statistics included."""
    import types

    import rdlmpc.protocol.mcaplog as mcaplog

    # the view pass's timings (rdlmpc.views metadata) are the only bytes that may differ: fixed here
    monkeypatch.setattr(mcaplog, "time", types.SimpleNamespace(monotonic=lambda: 0.0, process_time=lambda: 0.0))
    paths = []
    for fast in (True, False):
        path = tmp_path / f"fast{fast}.mcap"
        rec = McapRecorder(path, metadata=META, chunk_size=16 * 1024, flush_interval=None, fsync=False)
        assert rec._appender.ok  # the installed mcap is the one it knows
        rec._appender.ok = fast
        for key, payload, t in ALL:
            rec.write(key, payload, t)
        rec.flush()  # a flush mid-stream: a short chunk
        rec.close()
        paths.append(path)
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_nothing_is_decoded_during_the_run_and_the_views_equal_the_live_ones(tmp_path, monkeypatch):
    """views="close": no strict decode while writing valid samples (each passes the receipt check); the
    file then holds the same raw and view records as views="live" (the recorder before), in another order."""
    import rdlmpc.protocol.mcaplog as mcaplog

    files = {}
    for views in ("close", "live"):
        path = tmp_path / f"{views}.mcap"
        with McapRecorder(path, metadata=META, run=RUN, n_links=N, views=views) as rec:
            decodes = []
            real = mcaplog.decode_checked
            monkeypatch.setattr(mcaplog, "decode_checked", lambda *a, **kw: decodes.append(1) or real(*a, **kw))
            for key, payload, t in ALL:
                assert rec.write(key, payload, t)
            assert len(decodes) == (0 if views == "close" else len(ALL))
            monkeypatch.setattr(mcaplog, "decode_checked", real)
        assert rec.views == rec.written == len(ALL) and rec.rejected == 0
        files[views] = _file_records(path)
    for kind in ("msgpack", "json"):
        assert sorted(files["close"][kind]) == sorted(files["live"][kind]), kind
    assert read_run(tmp_path / "close.mcap").metadata["rdlmpc.views"]["made"] == "all"


def test_wire_head_and_tick_read_every_payload():
    """Every payload starts with its type's wire_head(run) and wire_tick reads its tick there, in each of
    msgpack's int widths; another run's head differs."""
    from rdlmpc.protocol.wire import wire_tick

    for _key, payload, _t in ALL:
        msg = decode_any(payload)
        head = type(msg).wire_head(RUN)
        assert payload.startswith(head) and wire_tick(payload, len(head))[0] == msg.k
        assert not payload.startswith(type(msg).wire_head("rec-2"))
    for k in (127, 128, 255, 256, 70_000, 2**33):
        m = Measurement(run=RUN, k=k, link=0, y=[1.0], t=0.0)
        head = Measurement.wire_head(RUN)
        assert wire_tick(m.encode(), len(head))[0] == k
    assert wire_tick(b"\xcd\x01", 0) is None and wire_tick(b"\xa1x", 0) is None and wire_tick(b"", 0) is None


def _broken_body(msg: Message) -> bytes:
    """``msg``'s payload with a body the strict decode refuses but its envelope intact."""
    d = msgpack.unpackb(msg.encode())
    d[list(d)[-1]] = "not a value of this field"
    return msgpack.packb(d, use_bin_type=True)


def test_bad_input_at_receipt_and_at_close_is_counted_and_kept(tmp_path, monkeypatch):
    """What the receipt check refuses (foreign key, another run, another link, too large, junk) is rejected
    at once, on the invalid channel with its note; what passes it but not the strict decode (a broken
    body, a payload cut after its tick) is written raw and rejected at close, noted with the decode's reason.
    Nothing raises, nothing received is lost, the views of the rest are all there."""
    import rdlmpc.protocol.mcaplog as mcaplog

    monkeypatch.setattr(mcaplog, "MAX_PAYLOAD", 4096)
    meas = Measurement(run=RUN, k=3, link=1, y=[1.0], t=0.0)
    good = ALL[:30]
    at_receipt = [
        ("some/foreign/key", b"", 1),
        (key_for(meas), Measurement(run="other", k=3, link=1, y=[1.0], t=0.0).encode(), 2),
        (key_for(meas), Measurement(run=RUN, k=3, link=2, y=[1.0], t=0.0).encode(), 3),  # another link's
        (key_for(meas).replace("/1/", f"/{N}/"), Measurement(run=RUN, k=3, link=N, y=[1.0], t=0.0).encode(), 4),
        (key_for(meas), meas.encode()[:-1] + b"\x00" * 5000, 5),  # over MAX_PAYLOAD
        (key_for(meas), b"\xc1\xc1", 6),
    ]
    cut = len(Measurement.wire_head(RUN)) + 1 + len(msgpack.packb("link")) + 1 + 2  # past its link: into y
    at_close = [(key_for(meas), _broken_body(meas), 7), (key_for(meas), meas.encode()[:cut], 8)]
    path = tmp_path / "bad.mcap"
    with McapRecorder(path, metadata=META, run=RUN, n_links=N) as rec:
        for key, payload, t in good:
            assert rec.write(key, payload, t)
        for key, payload, t in at_receipt:
            assert rec.write(key, payload, t) is False
        for key, payload, t in at_close:
            assert rec.write(key, payload, t) is True  # its envelope is right: the close-time pass judges
        n_meas = sum(1 for key, _p, _t in good if key.endswith("/measurement"))
        assert rec.rejected == len(at_receipt) and rec.by_type["Measurement"] == n_meas + len(at_close)
    assert rec.rejected == len(at_receipt) + len(at_close) and rec.rejected_late == len(at_close)
    assert rec.views == len(good) and rec.io_errors == 0
    log = read_run(path)
    views = log.metadata["rdlmpc.views"]
    assert float(views.pop("seconds")) >= 0 and float(views.pop("cpu_seconds")) >= 0
    assert views == {"made": "all", "views": str(len(good)), "without_view": "0", "command": "rdlmpc views"}
    assert sorted(log.rejected) == sorted((k, t, p) for k, p, t in at_receipt + at_close)
    assert len(log.messages) == len(good)
    notes = [json.loads(d) for topic, _lt, _pt, d in _file_records(path)["json"] if topic == REJECTED_TOPIC]
    assert len(notes) == len(at_receipt) + len(at_close)
    assert any(n["reason"] == f"size: {len(at_receipt[4][1])} bytes, more than 4096" for n in notes)
    assert notes[-2]["size"] == len(at_close[0][1]) and notes[-2]["reason"].startswith("Measurement.")  # at close
    assert notes[-1] == {"key": key_for(meas), "reason": "Message: malformed msgpack (ValueError)", "size": cut}


def test_over_the_budget_no_views_then_rdlmpc_views_makes_them(tmp_path, caplog):
    """Past view_budget the recorder keeps nothing: the file closes with its raw records and no views, says
    so in its metadata and in one warning naming the command; write_views (rdlmpc views) then makes a
    complete copy whose records equal those of a live-view recording."""
    from rdlmpc.protocol.mcaplog import write_views

    path = tmp_path / "big.mcap"
    with caplog.at_level(logging.WARNING, logger="rdlmpc"):
        with McapRecorder(path, metadata=META, run=RUN, n_links=N, view_budget=20_000) as rec:
            for key, payload, t in ALL:
                assert rec.write(key, payload, t)
    assert rec.views == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and f"rdlmpc views {path}" in warnings[0] and "MiB" in warnings[0]
    assert _file_records(path)["json"] == []
    assert read_run(path).metadata["rdlmpc.views"]["made"] == "none"
    copy = write_views(path, tmp_path / "big.views.mcap")
    assert copy.views == len(ALL) and copy.rejected == 0
    live = tmp_path / "live.mcap"
    with McapRecorder(live, metadata=META, run=RUN, n_links=N, views="live") as rec:
        for key, payload, t in ALL:
            rec.write(key, payload, t)
    a, b = _file_records(tmp_path / "big.views.mcap"), _file_records(live)
    assert a == b  # same records, same order: the copy writes as the live recorder did
    assert read_run(tmp_path / "big.views.mcap").metadata["config"] == META["config"]


def test_a_signal_ends_the_view_pass_and_the_file_still_closes(tmp_path):
    path = tmp_path / "stopped.mcap"
    rec = McapRecorder(path, metadata=META, run=RUN, n_links=N)
    for key, payload, t in ALL:
        rec.write(key, payload, t)
    polls = []
    made = rec.make_views(should_stop=lambda: polls.append(1) or len(polls) > 1)  # stops at the second poll
    rec.close()
    assert made == "partial" and rec.views == 256  # _STOP_POLL records, then the signal
    log = read_run(path)
    assert not log.truncated and len(log.messages) == len(ALL)
    assert log.metadata["rdlmpc.views"]["without_view"] == str(len(ALL) - 256)


def test_a_key_written_by_both_paths_numbers_its_records_once(tmp_path):
    """A payload whose envelope is not the one the receipt check knows (its map in another order) goes
    the strict way; on the same key as payloads of the raw path, both write one channel whose sequence
    numbers run 1, 2, 3, ... in the order written."""
    msgs = [Measurement(run=RUN, k=k, link=1, y=[float(k)], t=0.1 * k) for k in range(6)]
    key = key_for(msgs[0])

    def reordered(m: Measurement) -> bytes:
        return msgpack.packb(dict(reversed(list(msgpack.unpackb(m.encode()).items()))), use_bin_type=True)

    payloads = [m.encode() if k % 2 == 0 else reordered(m) for k, m in enumerate(msgs)]
    assert not payloads[1].startswith(Measurement.wire_head(RUN))  # the strict path's, indeed
    path = tmp_path / "both.mcap"
    with McapRecorder(path, metadata=META, run=RUN, n_links=N) as rec:
        for t, p in enumerate(payloads):
            assert rec.write(key, p, t + 1)
    with path.open("rb") as f:
        records = [(ch.topic, msg.sequence, msg.data) for _, ch, msg in make_reader(f).iter_messages()]
    raw = [(seq, data) for topic, seq, data in records if topic == key]
    assert raw == list(enumerate(payloads, start=1))
    assert [m for _, _, m in read_run(path).messages] == msgs
