"""Per-key rate limits and the flood triage (pure: no Zenoh; the clock is passed in)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from rdlmpc.protocol.keys import events_key, heartbeat_key, link_key, log_key, plant_key
from rdlmpc.protocol.messages import Estimate, Measurement, Plan
from rdlmpc.protocol.ratelimit import (
    BURST_TICKS,
    EVENT_BURST,
    EVENT_RATE,
    LOCKSTEP_TICK_RATE,
    LOG_BURST,
    LOG_RATE,
    RATE_HEADROOM,
    RateLimits,
    budget_of,
    peek_tick,
    sender_of,
)

RUN = "r1"


def test_each_key_names_the_sender_the_acl_allows() -> None:
    assert sender_of(link_key(RUN, 3, "measurement")) == "plant"
    assert sender_of(link_key(RUN, 3, "estimate")) == "agent-3"
    assert sender_of(link_key(RUN, 3, "control")) == "agent-3"
    assert sender_of(link_key(RUN, 3, "control"), central=True) == "central"
    assert sender_of(plant_key(RUN, "stats")) == "plant"
    assert sender_of(events_key(RUN, "launcher")) == "launcher"
    assert sender_of(heartbeat_key(RUN, "recorder")) == "recorder"
    assert sender_of("rdlmpc/r1/elsewhere") is None and sender_of("rdlmpc/r1/v1/bogus") is None
    # a node's invented keys share one bucket; tick topics have their own, heartbeats are time-based
    assert budget_of(f"rdlmpc/{RUN}/v1/node/agent-0/x1")[0] == budget_of(events_key(RUN, "agent-0"))[0]
    assert budget_of(link_key(RUN, 0, "estimate"))[2] == 1.0
    assert budget_of(link_key(RUN, 0, "heartbeat"))[2] == 0.0


def test_a_burst_of_warnings_never_starves_the_nodes_events() -> None:
    """The log key has a bucket of its own: a node's log records flooding far over its budget cost
    its life-cycle events nothing; and a node that forwards at its own cap (LOG_RATE a second after
    a LOG_BURST burst, protocol/nodelog.py) is never refused: exact counts, no tolerance."""
    assert budget_of(log_key(RUN, "plant"))[0] != budget_of(events_key(RUN, "plant"))[0]
    assert LOG_RATE < EVENT_RATE and LOG_BURST < EVENT_BURST
    lim = RateLimits.for_run(3, 1000, 0.1, realtime=True)
    refused = sum(lim.over_budget(log_key(RUN, "plant"), 1e-6 * n) is not None for n in range(10_000))
    assert refused > 0  # the storm is cut ...
    # ... events pass
    assert all(lim.over_budget(events_key(RUN, "plant"), 0.01) is None for _ in range(int(EVENT_BURST)))
    honest = RateLimits.for_run(3, 1000, 0.1, realtime=True)
    stamps = [0.0] * int(LOG_BURST) + [n / LOG_RATE for n in range(1, int(20 * LOG_RATE))]
    assert all(honest.over_budget(log_key(RUN, "agent-1"), t) is None for t in stamps) and honest.refused == {}


def test_honest_traffic_is_never_refused() -> None:
    """Every key at its honest rate (one message per tick at the fastest tick rate the budget
    assumes, plus heartbeats) for 20 simulated seconds: not one refusal (exact: no floating
    tolerance is involved, the budget has a margin of EVENT_RATE messages a second)."""
    for realtime, Ts in ((True, 0.1), (True, 0.01), (False, 0.05)):
        lim = RateLimits.for_run(3, 10_000, Ts, realtime)
        tick = Ts / RATE_HEADROOM if realtime else 1.0 / LOCKSTEP_TICK_RATE
        keys = [link_key(RUN, i, t) for i in range(3) for t in ("measurement", "estimate", "control", "certificate")]
        keys += [plant_key(RUN, "stats"), plant_key(RUN, "truth")]
        for n in range(int(20.0 / tick)):
            for key in keys:
                assert lim.over_budget(key, n * tick) is None, (realtime, Ts, key, n)
        assert lim.refused == {}


def test_cooperative_iterations_get_p_minus_one_plans_per_tick() -> None:
    """``rd_lmpc.iterations = p``: an agent's ``plan`` key carries p - 1 messages per tick. At that honest rate
    for 20 s nothing is refused; with the budget of one iteration fewer, the excess is refused (exact counts)."""
    assert budget_of(link_key(RUN, 0, "plan"), plans_per_tick=4)[2] == 4.0
    assert budget_of(link_key(RUN, 0, "plan"))[2] == 0.0  # no iterations: only the time-based allowance
    Ts, p = 0.1, 5
    tick = Ts / RATE_HEADROOM
    key = link_key(RUN, 0, "plan")
    lim = RateLimits.for_run(3, 10_000, Ts, realtime=True, plans_per_tick=p - 1)
    for n in range(int(20.0 / tick)):
        for _ in range(p - 1):
            assert lim.over_budget(key, n * tick) is None, n
    assert lim.refused == {}
    short = RateLimits.for_run(3, 10_000, Ts, realtime=True, plans_per_tick=p - 2)
    sent = int(20.0 / tick) * (p - 1)
    passed = sum(short.over_budget(key, (n // (p - 1)) * tick) is None for n in range(sent))
    assert passed < sent and short.refused == {"agent-0": sent - passed}


def test_a_flood_is_cut_to_the_budget() -> None:
    """50,000 samples on one key in 5 s: the key gets its burst plus its rate for 5 s, exactly
    (counts of whole samples: the bound is exact up to one sample of rounding)."""
    lim = RateLimits.for_run(3, 1000, 0.1, realtime=True)
    key = link_key(RUN, 0, "estimate")
    passed = sum(lim.over_budget(key, 5.0 * n / 50_000) is None for n in range(50_000))
    expected = BURST_TICKS + EVENT_BURST + 5.0 * (RATE_HEADROOM / 0.1 + EVENT_RATE)
    assert abs(passed - expected) <= 1
    assert lim.refused == {"agent-0": 50_000 - passed}
    # the other keys of the same sender and everybody else are untouched
    assert lim.over_budget(link_key(RUN, 0, "control"), 5.0) is None
    assert lim.over_budget(link_key(RUN, 1, "estimate"), 5.0) is None


def test_invented_keys_cannot_grow_the_limiter_without_bound() -> None:
    lim = RateLimits.for_run(2, 100, 0.1, realtime=True)
    for n in range(10_000):
        lim.over_budget(f"rdlmpc/{RUN}/v1/node/n{n}/events", 0.0)
        lim.triage(f"rdlmpc/{RUN}/v1/node/n{n}/events", b"")
    assert len(lim._buckets) <= lim._max_buckets() + 1 and len(lim._keys) <= 4 * lim._max_buckets()
    assert len(lim._seen) <= lim._max_buckets()


def estimate(k: int) -> bytes:
    return Estimate(
        run=RUN,
        k=k,
        link=0,
        x_prior=[0.1, 0.0],
        innovation=[0.0],
        sigma=np.eye(2) * 1e-4,
        q_lmax=1.0,
        plan=np.zeros((3, 2)),
        pi=np.zeros((2, 2)),
    ).encode()


def test_triage_lets_the_first_wanted_message_of_each_tick_through_once() -> None:
    lim = RateLimits.for_run(3, 50, 0.1, realtime=True)
    key = link_key(RUN, 0, "estimate")
    stale = estimate(0)
    assert peek_tick(stale) == 0 and peek_tick(b"\xc1garbage") is None and peek_tick(b"") is None
    assert peek_tick(Measurement(run=RUN, k=7, link=0, y=[0.0], t=0.7).encode()) == 7
    wanted = lambda k: k >= 5  # noqa: E731  (the receiver is at tick 5)
    assert not lim.triage(key, stale, wanted)  # stale: never
    assert lim.triage(key, estimate(5), wanted)  # the first message of the current tick
    assert not lim.triage(key, estimate(5), wanted)  # a copy: no
    assert lim.triage(link_key(RUN, 1, "estimate"), estimate(5), wanted)  # another key: its own record
    assert not lim.triage(key, estimate(51), None)  # past the end of the run
    assert not lim.triage(key, b"\x00\x01", None)


def plan(k: int, q: int) -> bytes:
    """A Plan of iterate ``q``; a negative one (which the message refuses) put in its encoding by hand."""
    raw = Plan(run=RUN, k=k, link=0, iteration=max(q, 0), plan=np.zeros((3, 2)), terminal_weight=np.eye(2)).encode()
    if q >= 0:
        return raw
    return msgpack.packb({**msgpack.unpackb(raw, raw=False), "iteration": q}, use_bin_type=True)


def test_triage_lets_each_iterate_of_a_tick_through_once_on_a_plan_key() -> None:
    """``rd_lmpc.iterations = p``: a tick has p - 1 plans on an agent's plan key (iterations 0 .. p - 2). Under a
    flood each of them passes the triage once, whatever the copies of earlier iterates sent before it; an
    iteration outside 0 .. p - 2 never passes; other keys still pass one message per tick."""
    p = 4
    lim = RateLimits.for_run(3, 50, 0.1, realtime=True, plans_per_tick=p - 1)
    key = link_key(RUN, 0, "plan")
    wanted = lambda k: k >= 5  # noqa: E731  (the receiver is at tick 5)
    assert not lim.triage(key, plan(4, 0), wanted)  # stale
    passed = []
    for q in range(p - 1):  # the flood repeats each iterate before the next one is sent
        passed += [lim.triage(key, plan(5, q), wanted) for _ in range(10)]
        passed += [lim.triage(key, plan(5, r), wanted) for r in range(q + 1)]  # copies of the earlier ones
    assert sum(passed) == p - 1  # each iterate exactly once
    assert [lim.triage(key, plan(5, q), wanted) for q in (p - 1, p, -1)] == [False] * 3  # never sent
    assert lim.triage(key, plan(6, p - 2), wanted)  # the next tick has its own places
    assert lim.triage(link_key(RUN, 0, "estimate"), estimate(5), wanted)
    assert not lim.triage(link_key(RUN, 0, "estimate"), estimate(5), wanted)  # one per tick there
    # a plan without an iteration field is not one the agents send
    assert not lim.triage(key, estimate(7), wanted)
    # no iterations configured: the plan key has one place per tick (nothing honest is sent there)
    one = RateLimits.for_run(3, 50, 0.1, realtime=True)
    assert one.triage(key, plan(5, 0), wanted) and not one.triage(key, plan(5, 1), wanted)


@pytest.mark.parametrize("Ts", [0.0, -0.1])
def test_a_nonpositive_sample_time_is_refused(Ts: float) -> None:
    with pytest.raises(ValueError, match="Ts: must be positive"):
        RateLimits.for_run(3, 10, Ts, realtime=True)
