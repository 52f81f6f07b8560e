"""The recorder's receive path (launch/recorder.py): Zenoh's FIFO taken a burst at a time, each sample's time.

A session of this process alone (no router, no listener, scouting off): local delivery only, no network.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from types import SimpleNamespace

import pytest
import zenoh

from rdlmpc.launch import recorder
from rdlmpc.launch.recorder import Batches, receipt_ns

pytestmark = pytest.mark.timeout(30)

#: how long a test waits for the watcher's wake-up [s] (local delivery takes microseconds)
WAKE_TIMEOUT = 5.0


@pytest.fixture
def local_session() -> Iterator[zenoh.Session]:
    conf = zenoh.Config.from_json5(
        '{mode: "peer", scouting: {multicast: {enabled: false}, gossip: {enabled: false}}, listen: {endpoints: []}}'
    )
    with zenoh.open(conf) as session:
        yield session


def _take_all(batches: Batches) -> list[int]:
    return [int(s.payload.to_bytes()) for s in batches.take()]


def test_every_sample_is_taken_in_order_a_burst_at_a_time_and_to_the_last_after_undeclaring(local_session, run_id):
    key = f"{run_id}/x"
    sub = local_session.declare_subscriber(f"{run_id}/**", zenoh.handlers.FifoChannel(recorder.RX_CAPACITY))
    batches = Batches(sub.handler)
    assert _take_all(batches) == []  # nothing handed over yet: the FIFO is not read behind the watcher's back
    got: list[int] = []
    for burst in range(3):
        for i in range(100):
            local_session.put(key, str(100 * burst + i))
        while len(got) < 100 * (burst + 1):
            assert batches.wake.wait(WAKE_TIMEOUT), f"no wake-up for burst {burst} ({len(got)} taken)"
            got += _take_all(batches)
    # queued, then the subscriber undeclared before anything is taken: all of it still comes, then closed
    for i in range(300, 350):
        local_session.put(key, str(i))
    sub.undeclare()
    deadline = time.monotonic() + WAKE_TIMEOUT
    while not batches.closed and time.monotonic() < deadline:
        batches.wake.wait(0.05)
        got += _take_all(batches)
    assert batches.closed
    assert got == list(range(350))


def test_a_sample_gets_the_routers_timestamp_or_else_the_recorders_clock():
    # NTP64 keeps a second's fraction in 32 bits (0.23 ns a step): the nanoseconds come back to within 1
    sec, nanos = 1_800_000_000, 123_456_789
    stamp = zenoh.Timestamp(zenoh.NTP64(sec, nanos), bytes(range(1, 17)))
    assert abs(receipt_ns(SimpleNamespace(timestamp=stamp)) - (sec * 1_000_000_000 + nanos)) <= 1
    before = time.time_ns()
    t = receipt_ns(SimpleNamespace(timestamp=None))
    assert before <= t <= time.time_ns()


class _BrokenFifo:
    """A FIFO whose blocking ``recv`` fails (as an unexpected error in Zenoh would), holding ``items``."""

    def __init__(self, items: list[int]) -> None:
        self.items = list(items)

    def recv(self) -> int:
        raise RuntimeError("broken")

    def try_recv(self) -> int | None:
        return self.items.pop(0) if self.items else None


def test_if_the_watcher_fails_the_fifo_is_read_on_each_wake_up_and_the_failure_said(caplog):
    batches = Batches(_BrokenFifo([1, 2, 3]))  # type: ignore[arg-type]
    assert batches.wake.wait(WAKE_TIMEOUT)  # the watcher's end wakes the loop
    batches._thread.join(WAKE_TIMEOUT)
    assert list(batches.take()) == [1, 2, 3] and batches.closed
    assert any("FIFO watcher stopped (RuntimeError('broken'))" in r.getMessage() for r in caplog.records)
