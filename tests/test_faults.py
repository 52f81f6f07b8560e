"""The test-only fault injector's seam (``protocol/faults.py``), without Zenoh: what it drops, delays and
lets through, and that a transport without RDLMPC_FAULTS has none."""

from __future__ import annotations

import threading

import pytest

from rdlmpc.protocol.faults import FAULTS_ENV, FaultInjector

pytestmark = pytest.mark.timeout(30)


def test_drops_only_on_matching_keys_and_counts_them() -> None:
    got, counted = [], []
    deliver = FaultInjector({"drop": 1.0, "keys": "estimate"}).wrap(lambda d, k: got.append(k), counted.append)
    deliver(b"x", "rdlmpc/r/v1/link/0/estimate")
    deliver(b"x", "rdlmpc/r/v1/link/0/control")
    assert got == ["rdlmpc/r/v1/link/0/control"] and counted == ["faults.dropped"]


def test_a_delayed_sample_arrives_later_in_order() -> None:
    got, done = [], threading.Event()

    def handle(data: bytes, key: str) -> None:
        got.append(data)
        if len(got) == 2:
            done.set()

    deliver = FaultInjector({"delay_ms": 1}).wrap(handle, lambda name: None)
    deliver(b"1", "k")
    deliver(b"2", "k")
    assert done.wait(10.0) and got == [b"1", b"2"]


def test_no_injector_without_the_variable_and_a_bad_one_is_refused(monkeypatch) -> None:
    monkeypatch.delenv(FAULTS_ENV, raising=False)
    assert FaultInjector.from_env() is None
    with pytest.raises(ValueError, match="unknown key"):
        FaultInjector({"dorp": 0.1})
