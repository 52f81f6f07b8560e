"""The plant's input policy (plant/policy.py), tick by tick, without Zenoh. Exact comparisons:
the policy only selects and copies inputs, it computes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.plant.policy import FRESH, HELD, LATE, PLANNED, ZEROED, LinkInputs, Sent, next_input


def sent(u: float, plan: list[float] = (), made_at: int | None = None) -> Sent:
    """A message; ``made_at`` None: made for the tick it arrives in (fresh) or the one before (late)."""
    return Sent(u=np.array([u]), plan=np.array(plan, dtype=float).reshape(-1, 1), k=-1 if made_at is None else made_at)


def drive(messages: dict[int, tuple[str, Sent]], ticks: int, zero_after: int = 1) -> list[tuple[float, str]]:
    """Run the policy over ``ticks``; ``messages[k] = ("fresh" | "late", Sent)`` arrives during tick k."""
    state, out = LinkInputs.start(1), []
    for k in range(ticks):
        kind, msg = messages.get(k, ("", None))
        if msg is not None and msg.k < 0:
            msg = msg._replace(k=k if kind == "fresh" else k - 1)
        u, source, state = next_input(
            state, k, msg if kind == "fresh" else None, msg if kind == "late" else None, zero_after
        )
        out.append((float(u[0]), source))
    return out


def test_without_plans_it_is_the_old_plant_late_held_then_zeroed() -> None:
    got = drive({0: ("fresh", sent(1.0)), 1: ("fresh", sent(2.0)), 3: ("late", sent(3.0))}, 7)
    assert got == [(1.0, FRESH), (2.0, FRESH), (2.0, HELD), (3.0, LATE), (3.0, HELD), (0.0, ZEROED), (0.0, ZEROED)]


def test_a_missed_input_takes_the_next_element_of_the_last_plan_then_holds_then_zeroes() -> None:
    got = drive({0: ("fresh", sent(1.0, [1.1, 1.2, 1.3]))}, 7, zero_after=2)
    assert got == [
        (1.0, FRESH),
        (1.1, PLANNED),
        (1.2, PLANNED),
        (1.3, PLANNED),
        (1.3, HELD),
        (1.3, HELD),
        (0.0, ZEROED),
    ]


def test_a_late_message_applies_what_it_planned_for_this_tick() -> None:
    # the input made at tick 1 arrives during tick 2: its plan[0] is u(2 | 1); plan[1] is then u(3 | 1)
    got = drive({0: ("fresh", sent(1.0, [9.0])), 2: ("late", sent(2.0, [2.2, 2.3]))}, 6)
    assert got == [(1.0, FRESH), (9.0, PLANNED), (2.2, LATE), (2.3, PLANNED), (2.3, HELD), (0.0, ZEROED)]


def test_a_fresh_input_always_wins_and_replaces_the_plan() -> None:
    got = drive({0: ("fresh", sent(1.0, [1.1, 1.2])), 1: ("fresh", sent(5.0))}, 4)
    assert got == [(1.0, FRESH), (5.0, FRESH), (5.0, HELD), (0.0, ZEROED)]


@pytest.mark.parametrize("zero_after", [0, 1, 3])
def test_a_link_that_never_spoke_is_held_at_zero_then_zeroed(zero_after: int) -> None:
    got = drive({}, zero_after + 2, zero_after)
    assert [s for _, s in got] == [HELD] * zero_after + [ZEROED] * 2
    assert all(u == 0.0 for u, _ in got)


def test_a_message_several_ticks_late_applies_the_row_of_its_plan_for_this_tick() -> None:
    # made at tick 1, arriving during tick 4: plan rows are u(2|1), u(3|1), u(4|1), u(5|1); tick 4 takes
    # row 2, tick 5 row 3, then the plan is spent: held (the link is alive), then zeroed
    got = drive({0: ("fresh", sent(1.0)), 4: ("late", sent(2.0, [2.2, 2.3, 2.4, 2.5], made_at=1))}, 8)
    assert got == [
        (1.0, FRESH),
        (1.0, HELD),
        (0.0, ZEROED),
        (0.0, ZEROED),
        (2.4, LATE),
        (2.5, PLANNED),
        (2.5, HELD),
        (0.0, ZEROED),
    ]


def test_a_late_message_older_than_the_one_applied_is_ignored() -> None:
    # the tick-2 message was applied fresh; a tick-1 message arriving during tick 3 changes nothing
    got = drive({2: ("fresh", sent(5.0, [5.1, 5.2])), 3: ("late", sent(9.0, [9.1, 9.2, 9.3], made_at=1))}, 5)
    assert got[2:] == [(5.0, FRESH), (5.1, PLANNED), (5.2, PLANNED)]


def test_a_late_message_whose_plan_is_spent_keeps_the_link_alive_but_applies_nothing_of_it() -> None:
    # made at tick 1 with a one-row plan (tick 2), arriving during tick 4: nothing of it reaches tick 4,
    # but the link spoke, so the plant holds (zero_after counts from this tick) rather than zeroing
    got = drive({0: ("fresh", sent(1.0)), 4: ("late", sent(7.0, [7.1], made_at=1))}, 7, zero_after=1)
    assert got == [(1.0, FRESH), (1.0, HELD), (0.0, ZEROED), (0.0, ZEROED), (0.0, HELD), (0.0, HELD), (0.0, ZEROED)]


def test_without_a_plan_only_a_message_one_sample_late_is_applied() -> None:
    got = drive({0: ("fresh", sent(1.0)), 3: ("late", sent(7.0, made_at=1))}, 5, zero_after=5)
    assert [s for _, s in got] == [FRESH, HELD, HELD, HELD, HELD]
