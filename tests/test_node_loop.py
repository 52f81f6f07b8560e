"""The agent node's loop helpers (agents/node.py) that need no network: the input's finite check before it goes on
the wire, and the poll of the inbox after a wake."""

from __future__ import annotations

import queue
from types import SimpleNamespace

import numpy as np
import pytest

from rdlmpc.agents.node import _finite, _poll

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
