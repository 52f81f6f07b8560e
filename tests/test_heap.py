"""protocol/heap.py: a node's start-up heap frozen before its ticks, unless the environment says not to."""

from __future__ import annotations

import gc

import pytest

from rdlmpc.protocol.heap import FREEZE_ENV, settle


@pytest.fixture
def unfrozen():
    gc.unfreeze()
    yield
    gc.unfreeze()


@pytest.mark.timeout(30)
def test_settle_freezes_what_survives_a_collection(unfrozen, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(FREEZE_ENV, raising=False)
    kept = [[i] for i in range(1000)]  # container objects the collector tracks
    assert gc.get_freeze_count() == 0
    assert settle()
    assert gc.get_freeze_count() >= len(kept)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("value", ["0", "off", "False", " no "])
def test_the_environment_turns_it_off(unfrozen, monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv(FREEZE_ENV, value)
    assert not settle()
    assert gc.get_freeze_count() == 0
