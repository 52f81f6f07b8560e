"""How the agents of one host process share its CPU within a tick (``--agents-per-process K``).

The K agents of a host run on K threads of one interpreter, so one of them runs Python at a time. Left to
the interpreter, a tick goes badly in two ways:

* **An estimate waits behind steps.** ``y(k)`` reaches the K agents at once. An agent whose co-hosted
  neighbours were quick has its estimates at once and starts its step, and the agents still to publish
  their own estimate wait for the interpreter behind it. An estimate is what another host's agent waits for
  (the host's edge agents' neighbours are in other processes), so every step taken before the last estimate
  is out delays the other hosts. So a step starts once every co-hosted agent has published its estimate of
  the tick (:meth:`HostTurns.wait_estimates`), or :data:`ESTIMATES_WAIT` after its own.
* **K steps at once.** Started together, K steps take the interpreter in turns: each step's
  wall time is then the host's whole work, and each hand-over between the threads costs a wake-up and the
  caches. One step at a time (:attr:`HostTurns.step`, a lock around the maths only, never around a wait or a
  message) finishes the same work with each step at its own length.

Neither changes what any agent computes: a lockstep run is the same run bit for bit.
"""

from __future__ import annotations

import threading

#: Seconds a step waits at most for the co-hosted agents' estimates of its tick after its own was published:
#: bounded, for a co-hosted agent that does not measure that tick (it lost its measurement, it left, it is
#: resynchronising). The K estimates take well under a millisecond each.
ESTIMATES_WAIT = 0.01
#: Ticks of estimate counts kept behind the newest one counted.
TICKS_KEPT = 4


class HostTurns:
    """The turns of the ``size`` agents of one host process (module notes)."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"a host has at least one agent, got {size}")
        self.size = size
        #: held by an agent's thread while it runs its maths (the filter and the controller's step)
        self.step = threading.Lock()
        self._lock = threading.Lock()
        self._sent: dict[int, int] = {}
        self._all: dict[int, threading.Event] = {}

    def _event(self, k: int) -> threading.Event:
        """Tick ``k``'s event (set once every agent published its estimate), made on first use; older ones dropped."""
        ev = self._all.get(k)
        if ev is None:
            ev = self._all[k] = threading.Event()
            for old in [j for j in self._all if j < k - TICKS_KEPT]:
                self._all.pop(old)
                self._sent.pop(old, None)
        return ev

    def expected(self, k: int) -> int:
        """How many estimates of tick ``k`` the host waits for: as many as tick ``k - 1`` had, else every agent's.
        Under plug and play an agent of the host may not be in the system (yet, or any more); a leave costs
        one tick's :data:`ESTIMATES_WAIT`, a join none."""
        return self._sent.get(k - 1, self.size)

    def estimated(self, k: int) -> None:
        """One agent of the host published its estimate of tick ``k``."""
        with self._lock:
            n = self._sent[k] = self._sent.get(k, 0) + 1
            ev = self._event(k)
            done = n >= self.expected(k)
        if done:
            ev.set()

    def wait_estimates(self, k: int, timeout: float = ESTIMATES_WAIT) -> bool:
        """Wait until every agent of the host published its estimate of tick ``k``, at most ``timeout`` seconds;
        whether they all did."""
        with self._lock:
            ev = self._event(k)
        return ev.wait(timeout)


class NoTurns:
    """An agent alone in its process: no one to wait for, no one to take turns with."""

    class _Free:
        def __enter__(self) -> None:
            return None

        def __exit__(self, *exc: object) -> None:
            return None

    step = _Free()

    def estimated(self, k: int) -> None:
        return None

    def wait_estimates(self, k: int, timeout: float = ESTIMATES_WAIT) -> bool:
        return True


__all__ = ["ESTIMATES_WAIT", "HostTurns", "NoTurns"]
