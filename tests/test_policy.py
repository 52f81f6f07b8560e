"""The plant's input policy (plant/policy.py), tick by tick, without Zenoh. Exact comparisons:
the policy only selects and copies inputs, it computes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from rdlmpc.plant.policy import FRESH, HELD, LATE, PLANNED, ZEROED, LinkInputs, Sent, next_input


def sent(u: float, plan: list[float] = ()) -> Sent:
    return Sent(u=np.array([u]), plan=np.array(plan, dtype=float).reshape(-1, 1))


def drive(messages: dict[int, tuple[str, Sent]], ticks: int, zero_after: int = 1) -> list[tuple[float, str]]:
    """Run the policy over ``ticks``; ``messages[k] = ("fresh" | "late", Sent)`` arrives during tick k."""
    state, out = LinkInputs.start(1), []
    for k in range(ticks):
        kind, msg = messages.get(k, ("", None))
        u, source, state = next_input(state, k, msg if kind == "fresh" else None, msg if kind == "late" else None,
                                      zero_after)
        out.append((float(u[0]), source))
    return out


def test_without_plans_it_is_the_old_plant_late_held_then_zeroed() -> None:
    got = drive({0: ("fresh", sent(1.0)), 1: ("fresh", sent(2.0)), 3: ("late", sent(3.0))}, 7)
    assert got == [(1.0, FRESH), (2.0, FRESH), (2.0, HELD), (3.0, LATE), (3.0, HELD), (0.0, ZEROED),
                   (0.0, ZEROED)]


def test_a_missed_input_takes_the_next_element_of_the_last_plan_then_holds_then_zeroes() -> None:
    got = drive({0: ("fresh", sent(1.0, [1.1, 1.2, 1.3]))}, 7, zero_after=2)
    assert got == [(1.0, FRESH), (1.1, PLANNED), (1.2, PLANNED), (1.3, PLANNED), (1.3, HELD), (1.3, HELD),
                   (0.0, ZEROED)]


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
