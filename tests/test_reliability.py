"""Reliability over real processes on localhost Zenoh (issue 6): bad input to live agents, a killed
recorder, dead and frozen agents, lost and late messages, two runs at once.

Every test gets its own router on a free 127.0.0.1 port and a fresh run id (multicast scouting
is off in every config :mod:`rdlmpc.protocol.zenohcfg` builds); readiness is by liveliness tokens
(inside the launcher and the plant) and bounded polling of conditions. The launcher runs
in-process (it must own the main thread for its signal handlers) while a helper thread
observes or injects; every child's log is printed at the end of a test (pytest shows it when
the test fails). ``docs/reliability.md`` lists each fault and the test that shows it.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rdlmpc.agents.reference import simulate
from rdlmpc.launch.inforce import decisions
from rdlmpc.launch.recording import trajectories
from rdlmpc.launch.replay import summarise
from rdlmpc.plant.discrete import discretise
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.fields import ProtocolError
from rdlmpc.protocol.keys import heartbeat_key, link_key
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import (
    MESSAGE_TYPES,
    Control,
    Estimate,
    Heartbeat,
    Measurement,
    NodeLog,
    PlantStats,
    RunEvent,
    decode_any,
    system_dims,
)
from rdlmpc.protocol.security import LAUNCHER
from rdlmpc.protocol.transport import RATE_LIMITS_ENV
from rdlmpc.protocol.zenohcfg import EmbeddedRouter, client_config, wait_matching

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference as _assert_matches_reference  # noqa: E402
from _fault_helpers import (  # noqa: E402  # noqa: E402
    dump_run_logs,
    killer,
    launch_beside,
    launch_logged,
    mutate,
    rejection_field,
    sample_estimate,
    sample_measurement,
    stats_watcher,
    stopped_counters,
    wait_until,
)
from _fault_helpers import node_pid as _pid

pytestmark = pytest.mark.network
ROOT = Path(__file__).resolve().parent.parent


def assert_matches_reference(path: Path) -> None:
    """Bit for bit: the shared check with no tolerance."""
    _assert_matches_reference(path, tol=0.0)


# ----------------------------------------------------------------------------------------------
# 1. Bad input to live agents
# ----------------------------------------------------------------------------------------------


@pytest.mark.timeout(150)
def test_bad_input_to_live_agents_is_counted_and_changes_nothing(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """~3000 bad messages on the agents' measurement and neighbour-estimate keys during a lockstep
    run: random bytes, mutated valid payloads (schema, version, shapes, NaN/Inf, types, missing or
    unknown fields, another run, cut or flipped bytes), well-formed ones for stale, far-future or
    after-the-end ticks, for the wrong link, and exact copies of the real measurements (first
    wins). The run completes, equals the reference loop bit for bit, and each agent's counters
    hold exactly the rejections its keys received, field by field."""
    # The burst is ~900 messages per key at once: the per-key rate limits would refuse most of
    # them before decoding (tests/test_ratelimit.py, and the flood test in tests/test_security.py).
    # Here every message must reach the decoders, whose rejections are counted field by field.
    monkeypatch.setenv(RATE_LIMITS_ENV, "off")  # the launcher's children inherit it
    # 30 s: the burst must be handled while the run goes on (~60 ticks/s here, fewer when loaded)
    cfg = preset("paper").replace(run={"duration": 30.0, "seed": 2})
    system = cfg.system_spec
    T, N, Ts = cfg.scenario.n_ticks, cfg.n_agents, cfg.run.Ts
    neighbours = {i: discretise(system, Ts).nominal[i].neighbours for i in range(N)}
    dims, ys = system_dims(system), system.output_slices  # what the agents' transports check
    ref = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
    out = tmp_path / "bad.mcap"
    run = run_id

    def inject() -> tuple[list[tuple[str, bytes, str]], int, int]:
        rng = random.Random(1234)
        with zenoh.open(client_config([zenoh_router.endpoint])) as s:
            ticks, sub = stats_watcher(s, run)
            wait_until(lambda: len(ticks) >= 6, 120, "tick 5 of the run")
            k_now = ticks[-1].k
            plan: list[tuple[str, bytes, str]] = []
            for i in range(N):
                mkey, ekey = link_key(run, i, "measurement"), link_key(run, i, "estimate")
                for key, cls, sample in ((mkey, Measurement, sample_measurement), (ekey, Estimate, sample_estimate)):
                    n = 0
                    while n < 440:
                        data = mutate(rng, sample(run, i, rng.randrange(T)))
                        f = rejection_field(cls, data, run, N, dims)
                        if f is not None:  # only what can never be mistaken for a good message
                            plan.append((key, data, f))
                            n += 1
                    for k in range(3):  # well-formed, stale
                        plan.append((key, sample(run, i, k).encode(), "stale"))
                    for j in range(10):  # well-formed, far future (beyond the run's end)
                        plan.append((key, sample(run, i, T + 1000 * j + 17).encode(), "future_tick"))
                    for j in range(5):  # well-formed, of another link on this link's key
                        plan.append((key, sample(run, (i + 1) % N, k_now + 3).encode(), "key_link"))
                # Exact copies of the real measurement, at most 5 ticks ahead of the agent (further
                # ahead, a held measurement makes the agent resynchronise: see agents/node.py).
                for k in range(k_now + 2, min(T, k_now + 7)):
                    m = Measurement(run=run, k=k, link=i, y=ref.y[k, ys[i]], t=k * Ts)
                    plan.append((mkey, m.encode(), "stale"))  # a duplicate, or stale once the tick is over
            rng.shuffle(plan)
            pubs = {}
            for key in {p[0] for p in plan}:
                # BLOCK, not the default DROP: a burst must not be thinned out by congestion control,
                # or the counts below would not be determinable.
                pubs[key] = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                wait_matching(pubs[key], 10.0)  # first-put-lost trap: the agent must be subscribed
            # Each agent's own rejected count, from its heartbeats: the burst is over for the test only
            # once every agent has handled its share (a faster run could otherwise end first).
            beats: dict[str, int] = {}

            def on_beat(sample: zenoh.Sample) -> None:
                hb = Heartbeat.decode(sample.payload.to_bytes())
                beats[hb.node] = int(hb.stats.get("rejected", 0))

            hb_subs = [s.declare_subscriber(heartbeat_key(run, f"agent-{i}"), on_beat) for i in range(N)]
            for key, data, _ in plan:
                pubs[key].put(data)
            want = {
                f"agent-{i}": sum(
                    1
                    for key, _, _ in plan
                    if key in {link_key(run, i, "measurement")} | {link_key(run, j, "estimate") for j in neighbours[i]}
                )
                for i in range(N)
            }
            wait_until(
                lambda: all(beats.get(n, 0) >= w for n, w in want.items()),
                30,
                "every agent to count its share of the burst",
            )
            k_end = ticks[-1].k
            for h in hb_subs:
                h.undeclare()
            sub.undeclare()
            return plan, k_now, k_end

    res, (plan, k_now, k_end) = launch_beside(inject, cfg, out, connect=zenoh_router.endpoint, run=run)
    print(f"injected {len(plan)} messages between ticks {k_now} and {k_end} of {T}")
    assert res.completed, res.reason
    assert k_end < T - 20, "the burst must end well before the run does (raise the duration)"
    assert_matches_reference(out)
    counters = stopped_counters(out)
    for i in range(N):
        keys = {link_key(run, i, "measurement")} | {link_key(run, j, "estimate") for j in neighbours[i]}
        want = Counter(label for key, _, label in plan if key in keys)
        got = counters[f"agent-{i}"]
        print(
            f"agent-{i}: expected {sum(want.values())} rejections, counted {got['rejected']}: "
            f"{ {k: v for k, v in sorted(got.items()) if k.startswith('rejected.')} }"
        )
        assert got["rejected"] == sum(want.values())
        assert got.get("rejected.stale_tick", 0) + got.get("rejected.duplicate_tick", 0) == want.pop("stale")
        for field, n in want.items():
            assert got.get(f"rejected.{field}", 0) == n, field
    # The recorder kept every injected payload too, next to the real messages (raw, as received).
    log = read_run(str(out))
    keys = {p[0] for p in plan}
    assert sum(log.counts.get(k, 0) for k in keys) == len(plan) + 2 * T * N


# ----------------------------------------------------------------------------------------------
# Decoders alone, heavier than tests/test_protocol.py
# ----------------------------------------------------------------------------------------------

FUZZ_PAYLOADS = 4_000  # per message type; tests/test_protocol.py and test_codec.py fuzz each field besides


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_every_decoder_rejects_bad_payloads_with_protocol_errors_only() -> None:
    """Seeded, so repeatable: FUZZ_PAYLOADS payloads per message type (random bytes and mutations of a
    valid message of that type), each fed to its type's decoder and to ``decode_any``; nothing
    but :class:`ProtocolError` may escape, and each call is fast (no hang)."""
    from test_protocol import SAMPLES  # one valid sample of every type

    rng = random.Random(6)
    by_type = {type(m): m for m in SAMPLES}
    assert set(by_type) == set(MESSAGE_TYPES)
    worst = 0.0
    for cls, msg in by_type.items():
        rejected = 0
        for _ in range(FUZZ_PAYLOADS):
            data = mutate(rng, msg)
            for decode in (cls.decode, decode_any):
                t0 = time.perf_counter()
                try:
                    decode(data, run=msg.run, n_links=3)
                except ProtocolError:
                    rejected += decode is decode_any
                worst = max(worst, time.perf_counter() - t0)
        print(f"{cls.__name__}: {FUZZ_PAYLOADS} payloads, {rejected} rejected by decode_any")
        assert rejected > 0.9 * FUZZ_PAYLOADS
    # The slowest decode is printed, not asserted: a wall-clock bound fails on a loaded machine, and a
    # decoder that hangs on some payload is caught by the test's timeout.
    print(f"slowest decode took {worst:.4f} s")


# ----------------------------------------------------------------------------------------------
# 2. Crash-safe recording
# ----------------------------------------------------------------------------------------------

MIN_TICKS_ON_DISK = 40  # several chunks' worth: the recorder flushes at least once a second (10 ticks)


def _ticks_on_disk(out: Path, snapshot: Path) -> int:
    """How many plant ticks the complete chunks of the growing recording hold now."""
    if not out.exists() or out.stat().st_size == 0:
        return 0
    snapshot.write_bytes(out.read_bytes())
    return sum(1 for _ in read_run(str(snapshot)).of_type(PlantStats))


@pytest.mark.timeout(150)
def test_sigkill_of_the_recorder_leaves_every_complete_chunk_readable(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str
) -> None:
    cfg = preset("paper").replace(run={"duration": 300.0})
    out = tmp_path / "killed.mcap"
    killed_at: list[int] = []
    on_disk: list[int] = []

    def kill_recorder() -> None:
        with zenoh.open(client_config([zenoh_router.endpoint])) as s:
            ticks, sub = stats_watcher(s, run_id)
            # Killed once complete chunks with enough ticks are on disk, read from a copy of the growing
            # file: how far the recorder lags the plant depends on the machine's load, not on the test.
            wait_until(
                lambda: _ticks_on_disk(out, tmp_path / "snapshot.mcap") >= MIN_TICKS_ON_DISK,
                120,
                "ticks being recorded",
            )
            on_disk.append(_ticks_on_disk(out, tmp_path / "snapshot.mcap"))
            killed_at.append(ticks[-1].k)
            os.kill(_pid(out, "recorder"), signal.SIGKILL)
            sub.undeclare()

    res, _ = launch_beside(kill_recorder, cfg, out, connect=zenoh_router.endpoint, run=run_id)
    assert not res.completed and any(d.node == "recorder" and "SIGKILL" in d.how for d in res.died), res.died
    p = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", "replay", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    print(p.stdout, p.stderr[-3000:])
    assert p.returncode == 7  # the file's own code: truncated (protocol/mcapcheck.py), whatever the verdict
    assert "TRUNCATED recording: recovered every complete chunk" in p.stdout
    s = summarise(str(out))
    log = read_run(str(out))
    recovered = sorted(m.k for _, _, m in log.of_type(PlantStats))
    assert recovered == list(range(len(recovered)))  # a prefix of the run, nothing missing inside it
    # the file only grows, so whatever complete chunks held before the kill is recovered after it
    assert s.truncated and len(recovered) >= on_disk[0] >= MIN_TICKS_ON_DISK
    print(
        f"recorder killed at tick {killed_at[0]}; the plant ran {res.ticks} ticks; recovered "
        f"{len(recovered)} ticks, {s.lost_bytes} bytes after the last complete record lost"
    )
    assert len(recovered) <= res.ticks
    # the views are made at close: the killed file has none, `rdlmpc views` writes a copy with every one
    assert log.counts.get("/plant/stats", 0) == 0
    v = subprocess.run(
        [sys.executable, "-m", "rdlmpc.launch.cli", "views", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert v.returncode == 0, v.stderr[-3000:]
    copy = read_run(str(out.with_name("killed.views.mcap")))
    assert [(k, t, m.encode()) for k, t, m in copy.messages] == [(k, t, m.encode()) for k, t, m in log.messages]
    assert copy.metadata["rdlmpc.views"]["made"] == "all" and copy.counts["/plant/stats"] == len(recovered)


# ----------------------------------------------------------------------------------------------
# 3. Dead agent (SIGKILL, restarted) and frozen agent (SIGSTOP)
# ----------------------------------------------------------------------------------------------


@pytest.mark.timeout(170)
def test_killed_agent_is_bridged_then_restarted_and_rejoins(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str
) -> None:
    zero_after = 1
    # The plant waits input_deadline per tick for a missing input, so the outage lasts about
    # (restart time) / input_deadline ticks: a restarted agent is ready in ~0.5-1 s (its
    # problems come from the disk cache), so 0.2 s gives several ticks, enough to reach zero.
    cfg = preset("paper").replace(
        run={"duration": 12.0, "zero_after": zero_after, "input_deadline": 0.2, "neighbour_deadline": 0.1}
    )
    T = cfg.scenario.n_ticks
    out = tmp_path / "dead.mcap"
    kill_agent, kill = killer(zenoh_router.endpoint, run_id, out, "agent-1", at_tick=20)
    res, _ = launch_beside(kill_agent, cfg, out, connect=zenoh_router.endpoint, run=run_id)
    print(res.restarted, res.peer_events)
    assert res.completed, res.reason
    assert any(r.startswith("agent-1") and "SIGKILL" in r for r in res.restarted)
    assert any(node == "agent-1" and ev == "liveliness_lost" for _, node, ev in res.peer_events)

    log = read_run(str(out))
    stats = sorted((m for _, _, m in log.of_type(PlantStats)), key=lambda m: m.k)
    assert len(stats) == T
    # the outage: ticks after the last one the killer saw done (before it, a loaded machine can make the live
    # agent 1 miss the 0.2 s input deadline now and then, which is no outage)
    out_ticks = [m.k for m in stats if m.k > kill["k"] and (1 in m.planned or 1 in m.held or 1 in m.zeroed)]
    first, last = out_ticks[0], out_ticks[-1]
    assert out_ticks == list(range(first, last + 1)), "one outage, no gap"
    # The plant's fallback (plant/policy.py): the dead agent's last plan, element by element, then
    # its last input for zero_after ticks, then zero. Exact: the plant only copies the plan's
    # (already saturated) elements.
    plan = {m.k: np.array(m.plan) for _, _, m in log.of_type(Control) if m.link == 1}[first - 1]
    H = len(plan)
    assert H > 0, "agent 1 sends an input plan"
    for m in stats[first : last + 1]:
        n = m.k - first + 1
        assert (1 in m.planned) == (n <= H), (m.k, n, H)
        assert (1 in m.held) == (H < n <= H + zero_after) and (1 in m.zeroed) == (n > H + zero_after)
        if n <= H:
            assert m.u_applied[1] == plan[n - 1][0]
        elif n > H + zero_after:
            assert m.u_applied[1] == 0.0
    # Neighbours noticed through liveliness within a second, and decided with their own prediction.
    evs = [(t, m) for _, t, m in log.of_type(RunEvent)]
    for j in (0, 2):
        t_down = min(
            t
            for t, m in evs
            if m.node == f"agent-{j}" and m.event == "peer_down" and m.detail.startswith("agent-1") and t >= kill["t"]
        )
        latency = (t_down - kill["t"]) / 1e9
        print(f"agent-{j} noticed the death of agent-1 after {latency * 1e3:.1f} ms (recorded time)")
        assert latency < 1.0
        certs = {d.k: d.control for d in decisions(log, False).by_tick.values() if d.link == j}
        assert all(certs[k].neighbours_missing == (1,) for k in range(first + 1, last))
    launcher = {m.event for _, m in evs if m.node == "launcher"}
    assert {"liveliness_lost", "restarted"} <= launcher
    # The new agent-1 rejoined from the current measurement and the loop settled again.
    sync = [m for _, m in evs if m.node == "agent-1" and m.event == "synchronised"]
    assert len(sync) == 1 and first < sync[0].k <= last + 1
    assert last - first + 1 > 1, "the outage should last more than one tick"
    assert T - last > 40, "the rejoined agent should run for a while (raise the duration)"
    x = {
        m.k: np.array(m.x)
        for _, _, m in log.of_type(__import__("rdlmpc.protocol.messages", fromlist=["PlantTruth"]).PlantTruth)
    }
    print(
        f"outage ticks {first}..{last} ({last - first + 1}), rejoined at {sync[0].k}; "
        f"|x| at rejoin {np.abs(x[last]).max():.2e}, at the end {np.abs(x[T - 1]).max():.2e}"
    )
    assert np.abs(x[T - 1]).max() < 0.02
    assert all(1 not in m.held and 1 not in m.zeroed and 1 not in m.planned for m in stats[last + 1 :])


@pytest.mark.timeout(150)
def test_frozen_agent_is_caught_by_the_heartbeat_then_recovers(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str
) -> None:
    cfg = preset("paper").replace(run={"duration": 12.0, "input_deadline": 0.5, "neighbour_deadline": 0.2})
    out = tmp_path / "frozen.mcap"
    marks: dict[str, float] = {}

    def freeze_agent() -> None:
        with zenoh.open(client_config([zenoh_router.endpoint])) as s:
            launcher_events: list[tuple[float, RunEvent]] = []

            def on_event(sample: zenoh.Sample) -> None:
                try:
                    ev = RunEvent.decode(sample.payload.to_bytes(), run=run_id)
                except ProtocolError:
                    return
                if (ev.node == "launcher" and ev.detail == "agent-1") or ev.detail == "agent-1 heartbeat_stale":
                    launcher_events.append((time.monotonic(), ev))

            ev_sub = s.declare_subscriber(f"rdlmpc/{run_id}/v1/node/*/events", on_event)
            ticks, sub = stats_watcher(s, run_id)
            wait_until(lambda: len(ticks) >= 20, 120, "tick 20")
            pid = _pid(out, "agent-1")
            marks["t_stop"] = time.monotonic()
            os.kill(pid, signal.SIGSTOP)
            try:
                wait_until(
                    lambda: any(e.event == "heartbeat_stale" for _, e in launcher_events),
                    5.0,
                    "the launcher to see a stale heartbeat",
                )
                marks["t_stale"] = next(t for t, e in launcher_events if e.event == "heartbeat_stale")
                marks["k_stop"] = ticks[-1].k
                wait_until(
                    lambda: {e.node for _, e in launcher_events if e.event == "peer_down"} >= {"agent-0", "agent-2"},
                    3.0,
                    "the neighbours to see it down",
                )
            finally:
                os.kill(pid, signal.SIGCONT)
            marks["t_cont"] = time.monotonic()
            wait_until(lambda: any(e.event == "up" for _, e in launcher_events), 10.0, "agent-1 up again")
            sub.undeclare()
            ev_sub.undeclare()

    res, _ = launch_beside(freeze_agent, cfg, out, connect=zenoh_router.endpoint, run=run_id)
    detect = marks["t_stale"] - marks["t_stop"]
    print(
        f"frozen agent seen as down after {detect:.2f} s (heartbeat timeout 1.5 s, period 0.5 s); "
        f"events {res.peer_events}"
    )
    assert 1.0 <= detect <= 2.5
    assert res.completed and not res.died and not res.restarted, res
    log = read_run(str(out))
    stats = sorted((m for _, _, m in log.of_type(PlantStats)), key=lambda m: m.k)
    assert any(1 in m.planned or 1 in m.held or 1 in m.zeroed for m in stats)  # its plan first (plant/policy.py)
    assert all(1 not in m.held and 1 not in m.zeroed for m in stats[-50:])  # back in the loop
    evs = [m for _, _, m in log.of_type(RunEvent)]
    for j in (0, 2):  # the neighbours saw it too, and stopped waiting for it
        assert any(
            m.node == f"agent-{j}" and m.event == "peer_down" and m.detail == "agent-1 heartbeat_stale" for m in evs
        ), j
    assert {m.node for m in evs if m.event == "stopped"} >= {"agent-0", "agent-1", "agent-2", "plant"}
    # replay names the outage from the file alone, with the ticks the launcher saw it span (launch/outages.py)
    (o,) = summarise(str(out)).outages
    (launched,) = res.outages
    assert (o.node, o.why, o.ticks, o.planned, o.held, o.zeroed) == (
        "agent-1",
        "heartbeat_stale",
        launched.ticks,
        launched.planned,
        launched.held,
        launched.zeroed,
    )
    assert o.end is not None and o.end.tick == launched.end.tick  # it came back, at the tick the launcher saw


# ----------------------------------------------------------------------------------------------
# 4. Lost and late messages (test-only fault injector, RDLMPC_FAULTS)
# ----------------------------------------------------------------------------------------------


@pytest.mark.timeout(150)
def test_rd_lmpc_stays_stable_with_10_percent_of_neighbour_estimates_dropped(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = preset("paper").replace(run={"duration": 10.0, "seed": 1, "neighbour_deadline": 0.05})
    T = cfg.scenario.n_ticks
    monkeypatch.setenv("RDLMPC_FAULTS", json.dumps({"drop": 0.1, "delay_ms": 2, "keys": "estimate", "seed": 1}))
    out = tmp_path / "drops.mcap"
    res = launch_logged(cfg, out, connect=zenoh_router.endpoint, run=run_id)
    assert res.completed, res.reason
    ref = simulate(cfg.scenario, cfg.run.method, cfg.method_params)  # the same seed, no faults
    s = summarise(str(out))
    counters = stopped_counters(out)
    dropped = sum(counters[f"agent-{i}"].get("faults.dropped", 0) for i in range(3))
    missing = sum(counters[f"agent-{i}"].get("neighbour_missing", 0) for i in range(3))
    received = 4 * T  # agent 0 and 2 hear one neighbour, agent 1 two
    _, x, u = trajectories(str(out))
    penalty = s.cost / ref.cost() - 1
    print(
        f"dropped {dropped} of {received} neighbour estimates ({dropped / received:.1%}), "
        f"{missing} neighbour slots bridged by own prediction; cost {s.cost:.6f} vs {ref.cost():.6f} "
        f"without faults: penalty {penalty:+.2%}; final max|x| {np.abs(x[-1]).max():.2e}"
    )
    assert 0.05 * received <= dropped <= 0.15 * received
    assert missing >= dropped
    assert s.bound_violations == 0
    assert np.isfinite(s.cost) and penalty < 0.25
    assert np.abs(x[-1]).max() < 0.02  # settled, as without faults
    assert np.abs(x[-1]).max() <= 10 * max(np.abs(ref.x[-2]).max(), 1e-3)


@pytest.mark.timeout(150)
def test_a_missed_iteration_deadline_keeps_the_last_iterate_certified(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``rd_lmpc.iterations = 3``, lockstep, 5 ticks; agent 1's Plans never reach anyone (test-only injector,
    every node's receive path). Each tick agents 0 and 2 wait for agent 1's iterate 0 up to the deadline,
    miss it and keep their iterate 0; agent 1 makes iterate 1 from theirs, then misses their iterate 1 (they
    stopped iterating) and keeps its iterate 1. Every miss is counted (``iteration_missed``, one per agent and
    tick) and said in the certificate's detail, every applied input is certified (replay's count), and the
    run equals the reference loop with the same iterates left out (exactly: the same float64 operations).
    The input deadline is raised so that the plant never holds an input while the agents wait (1 s each)."""
    from rdlmpc.agents.agent import LinkAgent
    from rdlmpc.launch.summary_text import format_summary
    from rdlmpc.protocol.cachedir import cache_dir
    from rdlmpc.protocol.messages import Plan
    from rdlmpc.protocol.problemcache import DiskProblemCache

    cfg = preset("paper").replace(rd_lmpc={"iterations": 3}, run={"duration": 0.5, "input_deadline": 5.0})
    T = cfg.scenario.n_ticks
    monkeypatch.setenv("RDLMPC_FAULTS", json.dumps({"drop": 1.0, "keys": "/link/1/plan"}))
    out = tmp_path / "missed.mcap"
    res = launch_logged(cfg, out, connect=zenoh_router.endpoint, run=run_id)
    assert res.completed, res.reason
    counters = stopped_counters(out)
    assert [counters[f"agent-{i}"].get("iteration_missed", 0) for i in range(3)] == [T, T, T], counters
    assert [counters[f"agent-{i}"].get("faults.dropped", 0) for i in range(3)] == [2 * T, 0, 2 * T]
    log = read_run(str(out))
    details = {(d.link, d.k): d.certificate.detail for d in decisions(log, False).by_tick.values()}
    assert len(details) == 3 * T
    for (link, k), detail in details.items():
        want = (
            "iterate 2 of 2 not made: no plan from [0, 2]" if link == 1 else "iterate 1 of 2 not made: no plan from [1]"
        )
        assert want in detail, (link, k, detail)
    # what was sent: agents 0 and 2 stopped after iterate 0, agent 1 after iterate 1 (the recorder heard all)
    sent = sorted((m.link, m.k, m.iteration) for _, _, m in log.of_type(Plan))
    assert sent == sorted([(j, k, 0) for j in (0, 2) for k in range(T)] + [(1, k, q) for k in range(T) for q in (0, 1)])
    s = summarise(str(out))
    assert s.inputs_applied == s.inputs_certified == 3 * T
    assert f"applied inputs certified: {3 * T}/{3 * T}" in format_summary(s)

    problems = DiskProblemCache(cache_dir())
    _, x, u = trajectories(str(out))
    free = simulate(cfg.scenario, cfg.run.method, cfg.method_params, problems=problems)  # no faults
    one = cfg.replace(rd_lmpc={"iterations": 1})  # no iterate at all (p = 1 is every iterate kept)
    first = simulate(one.scenario, one.run.method, one.method_params, problems=problems)
    assert not np.array_equal(u, free.u) and not np.array_equal(u, first.u)  # the comparison below can fail
    real = LinkAgent.iterate  # the reference loop with the iterates the faults prevented left out

    def iterate(self, q, neighbours):
        return real(self, q, neighbours) if (self.i, q) == (1, 1) else self._decision

    monkeypatch.setattr(LinkAgent, "iterate", iterate)
    ref = simulate(cfg.scenario, cfg.run.method, cfg.method_params, problems=problems)
    assert np.array_equal(x, ref.x[:-1]) and np.array_equal(u, ref.u)


# ----------------------------------------------------------------------------------------------
# 5. Isolation, and a clean stop loses nothing
# ----------------------------------------------------------------------------------------------

#: What the launcher may publish in a run that otherwise went well: a peer it saw go stale on a
#: loaded machine, and come back (launch/phases.py ``_peer_changes``); never a restart or a death.
LAUNCHER_INCIDENTS = frozenset({"heartbeat_stale", "liveliness_lost", "up"})


@pytest.mark.timeout(170)
def test_two_runs_at_once_never_see_each_other_and_record_everything(tmp_path: Path) -> None:
    outs = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rdlmpc.launch.cli",
                "run",
                "--duration",
                "2",
                "--seed",
                str(i),
                "--out",
                str(o),
                "--quiet",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
        )
        for i, o in enumerate(outs)
    ]
    try:
        results = [p.communicate(timeout=150) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for o in outs:
            dump_run_logs(o)
    for p, (so, se) in zip(procs, results):
        print(so, se[-3000:])
        assert p.returncode == 0
    runs = []
    for o in outs:
        log = read_run(str(o))
        run = log.metadata["rdlmpc.config"]["run"]
        runs.append(run)
        assert all(key.startswith(f"rdlmpc/{run}/v1/") for key in log.counts if not key.startswith("/")), run
        assert {m.run for _, _, m in log.messages} == {run}
        assert log.undecodable == 0
        # A clean stop loses nothing: every node's sent.* (its last event) == what the file holds.
        sent: Counter = Counter()
        for node, c in stopped_counters(o).items():
            for k, v in c.items():
                if k.startswith("sent."):
                    sent[k[5:]] += v
        # Node logs are best effort, in no node's sent.*, and the launcher's own events (a peer it saw
        # go stale on a machine loaded by two runs) are counted by no node (launch.replay.delivery):
        # both are left out of the comparison, and the launcher's may only be incidents.
        launcher = [m for _, _, m in log.of_type(RunEvent) if m.node == LAUNCHER]
        recorded = Counter(
            type(m).__name__
            for _, _, m in log.messages
            if not isinstance(m, NodeLog) and not (isinstance(m, RunEvent) and m.node == LAUNCHER)
        )
        print(
            f"{run}: published {sum(sent.values())}, recorded {sum(recorded.values())}: {dict(recorded)}; "
            f"the launcher's events: {[(m.event, m.detail) for m in launcher]}"
        )
        assert {m.event for m in launcher} <= LAUNCHER_INCIDENTS, launcher
        assert set(stopped_counters(o)) == {"plant", "recorder", "agent-0", "agent-1", "agent-2"}
        assert recorded == sent
        assert_matches_reference(o)
    assert runs[0] != runs[1]


@pytest.mark.timeout(150)
def test_realtime_late_input_is_applied_one_sample_late_not_zeroed(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Real time, Ts = 0.1 s: the plant receives link 1's input 120 ms late, every tick (test-only
    injector on the plant's receive path). Each one misses its deadline (counted) but is the
    freshest input of a live link: it is applied one sample late (``late_input``), link 1 is
    never zeroed (the fallback for a *dead* link, which made an overloaded run diverge), and the
    chain settles."""
    cfg = preset("paper").replace(run={"duration": 8.0, "mode": "realtime", "seed": 2})
    T = cfg.scenario.n_ticks
    # 120 ms: always past its own tick's end, and (with up to 80 ms for the step and the network,
    # on a loaded machine) still inside the next tick, where a late input is taken
    monkeypatch.setenv("RDLMPC_FAULTS", json.dumps({"delay_ms": 120, "keys": "link/1/control"}))
    out = tmp_path / "late.mcap"
    res = launch_logged(cfg, out, connect=zenoh_router.endpoint, run=run_id)
    assert res.completed, res.reason
    stats = sorted((m for _, _, m in read_run(str(out)).of_type(PlantStats)), key=lambda m: m.k)
    assert len(stats) == T
    late = stopped_counters(out)["plant"].get("late_input", 0)
    print(f"link 1 late every tick: {late} late inputs applied of {T} ticks; misses {stats[-1].deadline_misses_total}")
    # most ticks: a step slower than 80 ms on a loaded machine makes link 1 two samples late (then its plan)
    assert late >= 0.5 * T
    assert all(1 not in m.zeroed for m in stats)
    # late (held one sample behind), or, when even the late input missed on a loaded machine, the
    # next element of link 1's last plan: never zero
    assert all(1 in m.held or 1 in m.planned for m in stats[2:])
    # the others are on time but for the ticks a loaded machine makes late (how many is timing, printed), and
    # never zeroed
    assert not any(j in m.zeroed for m in stats for j in (0, 2))
    print(f"links 0 and 2 late on {sum(j in m.held for m in stats[2:] for j in (0, 2))} of {2 * (T - 2)} ticks")
    _, x, u = trajectories(str(out))
    assert np.all(np.abs(u) <= 4.0)
    assert np.abs(x[-1]).max() < 0.05, np.abs(x[-1]).max()  # settled with a one-sample delay on link 1
