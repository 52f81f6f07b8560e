"""The plant node's input collection (plant/node.py ``_collect``) with a stand-in transport: no Zenoh.

What matters under overload: a plant behind its real-time schedule (its deadline already past when
the tick starts) still takes the inputs already queued, and keeps per link only the newest late one.
"""

from __future__ import annotations

import queue
import threading
import time
import types
from collections import Counter

import numpy as np
import pytest

from rdlmpc.plant.node import TickInbox, _collect
from rdlmpc.plant.policy import decides_at
from rdlmpc.protocol.messages import Control


class _Inbox:
    """The two things ``_collect`` uses of a NodeTransport: its inbox and its counters."""

    def __init__(self, messages) -> None:
        self.inbox = TickInbox()
        for m in messages:
            self.inbox.put(m)
        self.counters: Counter = Counter()

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def reject(self, why: str, detail: str = "", key: str = "") -> None:
        self.counters[f"rejected.{why}"] += 1


def _control(k: int, link: int, u: float) -> Control:
    return Control(
        run="r1", k=k, link=link, u=np.array([u]), status="", step_time=0.0, plan=np.array([[u + 0.1], [u + 0.2]])
    )


def test_past_its_deadline_the_plant_still_takes_what_is_queued() -> None:
    tr = _Inbox([_control(5, 0, 1.0), _control(5, 1, 2.0)])
    already_past = time.monotonic() - 1.0
    got, late = _collect(tr, 5, 3, already_past, stop_early=False, made_at=[-1, -1, -1])
    assert sorted(got) == [0, 1] and late == {}
    assert float(got[1].u[0]) == 2.0 and got[1].k == 5
    assert tr.inbox.empty()


def test_the_newest_late_input_per_link_is_kept_and_older_ones_ignored() -> None:
    # link 0 sent for ticks 2 and 3 (both late at tick 5); link 1 for tick 1, older than the tick-2
    # message the plant already applied from; link 2's tick-4 message then its tick-3 one
    msgs = [_control(2, 0, 0.2), _control(3, 0, 0.3), _control(1, 1, 9.0), _control(4, 2, 2.4), _control(3, 2, 2.3)]
    tr = _Inbox(msgs)
    got, late = _collect(tr, 5, 3, time.monotonic() - 1.0, stop_early=False, made_at=[-1, 2, -1])
    assert got == {}
    assert {i: s.k for i, s in late.items()} == {0: 3, 2: 4}
    assert tr.counters["late_input"] == 3  # 0@2, 0@3, 2@4 were each the newest when they came
    assert tr.counters["rejected.stale_tick"] == 2  # 1@1 (older than applied), 2@3 (older than 2@4)


@pytest.mark.timeout(30)
def test_in_lockstep_the_plant_stops_waiting_once_the_links_due_are_in() -> None:
    """Scheduled decisions (``run.decide_every``): N = 3, d = 2, tick 4: links 0 and 2 are due; with both in it
    returns at once, long before its deadline (an hour away: a wait for link 1 would run into the timeout)."""
    tr = _Inbox([_control(4, 0, 1.0), _control(4, 2, 2.0)])
    due = frozenset(i for i in range(3) if decides_at(4, i, 2))
    got, late = _collect(tr, 4, 3, time.monotonic() + 3600.0, stop_early=True, made_at=[-1, -1, -1], waiting=due)
    assert due == {0, 2} and sorted(got) == [0, 2] and late == {}


#: When the stand-in agents answer y(0) [s]: after the plant started collecting (a plant that did not wait would
#: have found nothing queued); the test passes however late they are (the plant waits up to an hour).
ANSWER_AFTER_S = 0.05


class _Transport(_Inbox):
    """What the plant's tick uses of a NodeTransport: the inbox, counters, ``publish`` and ``tick``; an input
    of every link for tick 0 put by a stand-in agent once the measurements are out (``measured``)."""

    def __init__(self, n: int) -> None:
        super().__init__([])
        self.tick, self.n, self.measured = 0, n, 0

    def publish(self, msg) -> None:
        from rdlmpc.protocol.messages import Measurement

        if isinstance(msg, Measurement):
            self.measured += 1
            if self.measured == self.n:  # every y(0) out: the agents answer later, from another thread
                answer = threading.Timer(
                    ANSWER_AFTER_S, lambda k=msg.k: [self.inbox.put(_control(k, i, 0.0)) for i in range(self.n)]
                )
                answer.daemon = True
                answer.start()


class _Peers:
    def is_down(self, node: str) -> bool:
        return False


@pytest.mark.timeout(30)
def test_in_real_time_tick_0_waits_for_every_input_and_the_period_starts_after_it() -> None:
    """Tick 0 (plant/policy.py, the first tick): the period already over when y(0) goes out, every input of
    tick 0 is still fresh (the deadline is ``input_deadline``, an hour here: no timing), not a miss; tick 1
    starts once they are in. At tick 1, as far behind (the clock slips: a period to answer), no input comes: a miss
    for every link."""
    from rdlmpc.plant.node import _Ticks
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.protocol.config import preset

    cfg = preset("paper").replace(run={"mode": "realtime", "duration": 0.3, "input_deadline": 3600.0})
    sc, N = cfg.scenario, cfg.n_agents
    plant = SystemPlant(sc.system, cfg.run.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    tr = _Transport(N)
    ticks = _Ticks(cfg, "r1", tr, plant, _Peers(), [-1] * N)
    before = time.monotonic()
    t_next = ticks.tick(0, before - 10.0, realtime=True)  # the clock ten seconds behind: its period long over
    assert ticks.misses == 0 and t_next >= before
    tr.measured = -N  # no answer to tick 1's measurements
    ticks.tick(1, before - 10.0, realtime=True)
    assert ticks.misses == N


@pytest.mark.timeout(30)
def test_the_plant_is_woken_once_the_inputs_it_waits_for_are_in() -> None:
    """The TickInbox's take, lockstep: inputs put by another thread after the wait began (a late input of link 1
    and a PeerChange first, which do not end it); it returns with every due input however late they come (its
    deadline an hour away: a wake never sent would run into the test's timeout), and files the late one too."""
    from rdlmpc.protocol.peers import PeerChange

    tr = _Inbox([])
    answers = [_control(6, 1, 0.5), PeerChange("agent-1", False, "test"), _control(7, 0, 1.0), _control(7, 1, 2.0)]
    answer = threading.Timer(ANSWER_AFTER_S, lambda: [tr.inbox.put(m) for m in answers])
    answer.daemon = True
    answer.start()
    got, late = _collect(tr, 7, 2, time.monotonic() + 3600.0, stop_early=True, made_at=[-1, -1])
    assert sorted(got) == [0, 1] and {i: s.k for i, s in late.items()} == {1: 6}
    assert tr.inbox.empty()


def test_a_tick_inbox_is_a_queue_for_other_readers() -> None:
    """What the plug-and-play wait for reports uses of it (plant/pnpnode.py): get, get_nowait, put back."""
    inbox = TickInbox()
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.0)
    inbox.put("a")
    inbox.put("b")
    assert inbox.get(timeout=0.0) == "a" and inbox.get_nowait() == "b" and inbox.empty()


@pytest.mark.parametrize("n_links", [3, 64])
def test_the_plants_stage_cost_is_the_systems_bit_for_bit(n_links: int) -> None:
    """PlantStats.stage_cost (SystemPlant.stage_cost, every agent's in one einsum) against System.stage_cost,
    agent by agent: equal to the bit (tolerance 0: the recording's content must not change), at states and
    inputs over ten decades."""
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.protocol.config import preset

    cfg = preset("fast").replace(chain={"n_links": n_links}, run={"duration": 0.2})
    sc = cfg.scenario
    plant = SystemPlant(sc.system, cfg.run.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    assert plant._weights is not None  # the chain's agents are all of one size: the one-call path
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.standard_normal(sc.system.n_states) * 10.0 ** rng.uniform(-5, 5)
        u = rng.standard_normal(sc.system.n_inputs) * 10.0 ** rng.uniform(-5, 5)
        assert plant.stage_cost(x, u) == sc.system.stage_cost(x, u)


@pytest.mark.timeout(30)
def test_a_batch_of_messages_wakes_the_plant_before_its_deadline() -> None:
    """Real time (no input ends the wait): WAKE_BATCH messages queued by another thread wake the take, which
    returns them all, in order, long before its deadline (an hour away), so they are filed while the tick runs."""
    from rdlmpc.plant.node import WAKE_BATCH

    inbox = TickInbox()
    batch = [_control(3, i, float(i)) for i in range(WAKE_BATCH)]
    answer = threading.Timer(ANSWER_AFTER_S, lambda: [inbox.put(m) for m in batch])
    answer.daemon = True
    answer.start()
    taken = inbox.take(3, None, time.monotonic() + 3600.0)
    assert [m.link for m in taken] == list(range(WAKE_BATCH))


@pytest.mark.timeout(30)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_plant_waits_longer_for_the_first_inputs_than_for_any_later_ones(mode: str, monkeypatch) -> None:
    """plant/policy.py ``input_wait``: at tick 0 (every controller's most expensive decision) the plant waits
    ``FIRST_TICK_WAIT`` times ``input_deadline`` for the inputs, at later lockstep ticks ``input_deadline``. The
    deadline ``_collect`` gets is read, not waited for: ``_collect`` is replaced by one that returns every input,
    and the plant's clock by one that stands still (so the waits are exact, whatever the machine's load)."""
    from rdlmpc.plant import node as plant_node
    from rdlmpc.plant.node import _Ticks
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.plant.policy import FIRST_TICK_WAIT, input_wait
    from rdlmpc.protocol.config import preset

    assert input_wait(0, 2.0) == 2.0 * FIRST_TICK_WAIT and input_wait(1, 2.0) == 2.0 and FIRST_TICK_WAIT > 1
    cfg = preset("paper").replace(run={"mode": mode, "duration": 0.3, "input_deadline": 7.0})
    sc, N = cfg.scenario, cfg.n_agents
    plant = SystemPlant(sc.system, cfg.run.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    waits: list[float] = []

    now = 100.0

    def every_input(tr, k, n, deadline, **kw):
        waits.append(deadline - now)
        return {i: _control(k, i, 0.0) for i in range(n)}, {}

    monkeypatch.setattr(plant_node, "_collect", every_input)
    monkeypatch.setattr(plant_node, "time", types.SimpleNamespace(monotonic=lambda: now, sleep=lambda s: None))
    ticks = _Ticks(cfg, "r1", _Transport(N), plant, _Peers(), [-1] * N)
    t_next = ticks.tick(0, now, realtime=mode == "realtime")
    ticks.tick(1, t_next, realtime=mode == "realtime")
    assert waits[0] == 7.0 * FIRST_TICK_WAIT
    assert waits[1] == (7.0 if mode == "lockstep" else t_next + cfg.run.Ts - now)  # real time: its period's end
    assert ticks.misses == 0


def test_a_period_starts_on_its_schedule_unless_the_plant_began_it_more_than_the_slip_late() -> None:
    """plant/policy.py ``period_start``: on time, or late by up to ``CLOCK_SLIP`` of a period, the schedule holds
    (the plant catches up within the period); later than that, the period starts when the tick began."""
    from rdlmpc.plant.policy import CLOCK_SLIP, period_start

    Ts = 0.1
    assert period_start(10.0, 10.0, Ts) == 10.0
    assert period_start(10.0, 9.9, Ts) == 10.0  # early (never in a run): the schedule
    assert period_start(10.0, 10.0 + 0.99 * CLOCK_SLIP * Ts, Ts) == 10.0
    assert period_start(10.0, 10.0 + 1.01 * CLOCK_SLIP * Ts, Ts) == 10.0 + 1.01 * CLOCK_SLIP * Ts
    assert period_start(10.0, 18.0, Ts) == 18.0  # stopped for 8 s


@pytest.mark.timeout(30)
def test_a_real_time_plant_that_fell_behind_gives_the_links_a_whole_period_and_says_so(monkeypatch) -> None:
    """The plant stopped for 8 s (the clock stands still at ``now``, its schedule 8 s behind): tick 1's inputs are
    waited for until a period after the tick began, not until the deadline 8 s past, and the slip is counted
    (``clock_slipped``); the next tick is scheduled a period later. ``_collect`` returns every input."""
    from rdlmpc.plant import node as plant_node
    from rdlmpc.plant.node import _Ticks
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.protocol.config import preset

    cfg = preset("paper").replace(run={"mode": "realtime", "duration": 0.5})
    sc, N, Ts = cfg.scenario, cfg.n_agents, cfg.run.Ts
    plant = SystemPlant(sc.system, Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)
    now, deadlines = 100.0, []

    def every_input(tr, k, n, deadline, **kw):
        deadlines.append(deadline)
        return {i: _control(k, i, 0.0) for i in range(n)}, {}

    monkeypatch.setattr(plant_node, "_collect", every_input)
    monkeypatch.setattr(plant_node, "time", types.SimpleNamespace(monotonic=lambda: now, sleep=lambda s: None))
    tr = _Transport(N)
    ticks = _Ticks(cfg, "r1", tr, plant, _Peers(), [-1] * N)
    ticks.tick(0, now, realtime=True)
    t_next = ticks.tick(1, now - 8.0, realtime=True)  # scheduled 8 s ago
    assert deadlines[1] == now + Ts and t_next == now + Ts
    assert tr.counters["clock_slipped"] == 1 and ticks.misses == 0
    t_next = ticks.tick(2, now, realtime=True)  # on time: no slip
    assert t_next == now + Ts and tr.counters["clock_slipped"] == 1


@pytest.mark.timeout(30)
def test_a_lockstep_controller_up_but_slower_than_the_deadline_is_counted_every_tick_and_said_once(
    monkeypatch, caplog
) -> None:
    """Lockstep, no input of tick 1 or 2 by ``input_deadline`` while every controller is up (``_Peers``: none
    down): each missing input is counted ``input_from_live_controller_missing``, and one warning per run says
    what it means (the plant holds, the run leaves the reference loop) and what to raise. ``_collect`` is
    replaced by one that returns every input of tick 0 and none later; the clock stands still."""
    import logging

    from rdlmpc.plant import node as plant_node
    from rdlmpc.plant.node import _Ticks
    from rdlmpc.plant.plant import SystemPlant
    from rdlmpc.protocol.config import preset

    cfg = preset("paper").replace(run={"duration": 0.5, "input_deadline": 2.5})
    sc, N = cfg.scenario, cfg.n_agents
    plant = SystemPlant(sc.system, cfg.run.Ts, sc.uncertainty, sc.noise, sc.n_ticks, sc.seed)

    def inputs_of_tick_0(tr, k, n, deadline, **kw):
        return ({i: _control(k, i, 0.0) for i in range(n)} if k == 0 else {}), {}

    monkeypatch.setattr(plant_node, "_collect", inputs_of_tick_0)
    monkeypatch.setattr(plant_node, "time", types.SimpleNamespace(monotonic=lambda: 100.0, sleep=lambda s: None))
    tr = _Transport(N)
    ticks = _Ticks(cfg, "r1", tr, plant, _Peers(), [-1] * N)
    with caplog.at_level(logging.WARNING, logger="rdlmpc"):
        for k in range(3):
            ticks.tick(k, 100.0, realtime=False)
    assert tr.counters["input_from_live_controller_missing"] == 2 * N
    said = [r.getMessage() for r in caplog.records if "controllers are up" in r.getMessage()]
    assert len(said) == 1 and "input_deadline = 2.5 s" in said[0] and said[0].startswith("tick 1: lockstep")
