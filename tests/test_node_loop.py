"""The agent node's loop helpers (agents/node.py) that need no network: the input's finite check before it goes on
the wire, and the poll of the inbox after a wake."""

from __future__ import annotations

import queue
from types import SimpleNamespace

import numpy as np
import pytest

from rdlmpc.agents.base import ControlDecision, input_plan
from rdlmpc.agents.node import _finite, _input_plan, _poll

BIG = np.finfo(float).max  # finite; two of them overflow a sum to inf


@pytest.mark.parametrize(
    ("u", "finite"),
    [
        (np.array([0.5, -2.0]), True),
        (np.array([BIG, BIG]), True),  # the sum overflows: numpy's check decides
        (np.array([-BIG, -BIG, 1.0]), True),
        (np.array([np.nan]), False),
        (np.array([1.0, np.inf]), False),
        (np.array([np.inf, -np.inf]), False),  # the sum is NaN
        (np.zeros(0), True),
    ],
)
def test_an_input_is_finite_exactly_when_every_element_is(u: np.ndarray, finite: bool) -> None:
    assert _finite(u) is finite
    assert finite == bool(np.all(np.isfinite(u)))


def test_the_poll_returns_what_is_queued_in_order_then_none() -> None:
    tr = SimpleNamespace(inbox=queue.SimpleQueue())
    assert _poll(tr) is None
    tr.inbox.put("a")
    tr.inbox.put("b")
    assert [_poll(tr), _poll(tr), _poll(tr)] == ["a", "b", None]
    tr.inbox.put("c")
    assert _poll(tr, settle=0.01) == "c"


@pytest.mark.parametrize(
    "plan",
    [
        np.array([[0.5], [-1.0], [2.0]]),
        np.array([[BIG], [BIG]]),  # the sum overflows: input_plan decides
        np.array([[0.5], [np.nan]]),
        np.array([[np.inf], [-np.inf]]),
        np.array([[1.0, 2.0]]),  # another width: dropped
        np.zeros((0, 1)),
        np.array([[1], [2]]),  # not float64: input_plan's conversion
        np.array([[1.0], [2.0]], dtype=">f8"),  # not the native float64
        np.asfortranarray(np.array([[1.0], [2.0], [3.0]]))[::2],  # not contiguous
        [[1.0], [2.0]],
        None,
    ],
)
def test_the_loops_input_plan_is_input_plans(plan) -> None:
    """The plan the node sends: ``input_plan``'s, bit for bit (the same array where input_plan returns the plan)."""
    d = ControlDecision(u=np.zeros(1), u_plan=plan)
    got, ref = _input_plan(d, 1), input_plan(d, 1)
    assert got.dtype == ref.dtype and got.shape == ref.shape and got.tobytes() == ref.tobytes()
    if ref is plan:
        assert got is plan
