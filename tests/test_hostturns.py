"""The turns of a host's agents (agents/hostturns.py): pure, threads without Zenoh."""

from __future__ import annotations

import threading

import pytest

from rdlmpc.agents.hostturns import TICKS_KEPT, HostTurns, NoTurns

#: a wait that must end by an event, not by its timeout: long enough for any loaded machine
NEVER = 60.0


def test_a_tick_is_ready_once_every_agent_of_the_host_published_its_estimate():
    turns = HostTurns(3)
    turns.estimated(0)
    turns.estimated(0)
    assert not turns.wait_estimates(0, timeout=0.0)
    turns.estimated(0)
    assert turns.wait_estimates(0, timeout=0.0)
    assert not turns.wait_estimates(1, timeout=0.0)  # the next tick starts from none


def test_a_waiting_step_is_woken_by_the_last_estimate_from_another_thread():
    turns = HostTurns(2)
    turns.estimated(5)
    woke: list[bool] = []
    waiter = threading.Thread(target=lambda: woke.append(turns.wait_estimates(5, timeout=NEVER)))
    waiter.start()
    turns.estimated(5)
    waiter.join(NEVER)
    assert woke == [True]


def test_after_a_leave_the_host_waits_for_as_many_estimates_as_the_tick_before_had():
    turns = HostTurns(3)
    for _ in range(2):  # one of the three agents is not in the system at tick 7
        turns.estimated(7)
    assert not turns.wait_estimates(7, timeout=0.0)  # the tick of the leave waits its bounded time once
    assert turns.expected(8) == 2
    for _ in range(2):
        turns.estimated(8)
    assert turns.wait_estimates(8, timeout=0.0)


def test_only_the_last_ticks_counts_are_kept():
    turns = HostTurns(1)
    for k in range(100):
        turns.estimated(k)
    assert len(turns._all) <= TICKS_KEPT + 1 and len(turns._sent) <= TICKS_KEPT + 1
    assert turns.wait_estimates(99, timeout=0.0)


def test_the_step_turn_lets_one_agent_in_at_a_time():
    turns = HostTurns(2)
    with turns.step:
        assert not turns.step.acquire(blocking=False)
    assert turns.step.acquire(blocking=False)
    turns.step.release()


def test_an_agent_alone_waits_for_no_one():
    alone = NoTurns()
    alone.estimated(3)
    assert alone.wait_estimates(3, timeout=0.0)
    with alone.step:
        pass


def test_a_host_of_no_agents_is_refused():
    with pytest.raises(ValueError, match="at least one agent"):
        HostTurns(0)
