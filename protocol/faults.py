"""Test-only: the receive-path fault injector of ``RDLMPC_FAULTS`` (drops and delays samples).

:class:`~rdlmpc.protocol.transport.NodeTransport` puts :meth:`FaultInjector.wrap` in front of its
decoder only when the variable is set: the production receive path does not carry it. ``tests/test_reliability.py``
sets it for the lost- and
late-message runs.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import random
import threading
import time
from typing import Any, Callable

from ..plant.validate import check_keys

log = logging.getLogger("rdlmpc")

#: Environment variable of the test-only receive-path fault injector.
FAULTS_ENV = "RDLMPC_FAULTS"


class FaultInjector:
    """Test-only: drop and delay received samples (configured by ``RDLMPC_FAULTS``, JSON).

    ``drop`` (probability), ``delay_ms`` (extra latency added in a delivery thread, order kept),
    ``keys`` (substring a key must contain, default every key) and ``seed`` (of the drop draws).
    The drop decisions come from one seeded RNG per process, so a run with faults is repeatable
    up to thread timing. Dropped samples are counted as ``faults.dropped``.
    """

    def __init__(self, spec: dict[str, Any]) -> None:
        check_keys(FAULTS_ENV, spec, ("drop", "delay_ms", "keys", "seed"))
        self.drop = float(spec.get("drop", 0.0))
        self.delay = float(spec.get("delay_ms", 0.0)) / 1000.0
        self.keys = str(spec.get("keys", ""))
        if not 0.0 <= self.drop <= 1.0 or self.delay < 0:
            raise ValueError(f"{FAULTS_ENV}: drop must be in [0, 1] and delay_ms >= 0, got {spec}")
        self._rng = random.Random(int(spec.get("seed", 0)))
        self._lock = threading.Lock()
        self._q: queue.Queue[tuple[float, Callable[[], None]]] | None = None
        if self.delay > 0:
            self._q = queue.Queue()
            threading.Thread(target=self._deliver, name="fault-delay", daemon=True).start()

    @classmethod
    def from_env(cls) -> "FaultInjector | None":
        raw = os.environ.get(FAULTS_ENV, "").strip()
        if not raw:
            return None
        inj = cls(json.loads(raw))
        log.warning("TEST-ONLY fault injector active: %s", raw)
        return inj

    def wrap(self, handle: Callable[[bytes, str], None], count: Callable[[str], None]) -> Callable[[bytes, str], None]:
        """``handle(data, key)`` behind the faults: a sample on a matching key is dropped (counted
        ``faults.dropped`` by ``count``) or delivered ``delay_ms`` later, in order."""

        def faulty(data: bytes, key: str) -> None:
            if not self.applies(key):
                return handle(data, key)
            if self.dropped():
                count("faults.dropped")
                return
            if self.delay > 0:
                self.later(lambda: handle(data, key))
                return
            handle(data, key)

        return faulty

    def applies(self, key: str) -> bool:
        return self.keys in key

    def dropped(self) -> bool:
        with self._lock:
            return self._rng.random() < self.drop

    def later(self, fn: Callable[[], None]) -> None:
        assert self._q is not None
        self._q.put((time.monotonic() + self.delay, fn))

    def _deliver(self) -> None:
        assert self._q is not None
        while True:
            due, fn = self._q.get()
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # the injected latency itself
            try:
                fn()
            except Exception as exc:  # a closing session: nothing left to deliver to
                log.debug("delayed delivery failed: %s", exc)


__all__ = ["FAULTS_ENV", "FaultInjector"]
