"""One thread per process for the periodic work of every node it runs: heartbeats and peer checks.

Each node sends a heartbeat every ``heartbeat_period`` (:class:`~rdlmpc.protocol.transport.NodeTransport`) and
checks its peers every 0.1 s (:class:`~rdlmpc.protocol.peers.PeerMonitor`). With a thread of its own for each,
a host of K agents (``--agents-per-process K``) woke 2 K threads, each taking the GIL from the agents' loops,
about 12 K times a second. Here one thread does all of it: each job runs on a grid of its period counted from
the process's start, so the jobs of one period (every agent's peer check) run in one wake-up, and a period that
divides another (0.1 s and 0.5 s) shares its wake-ups. A job still runs as its own node: its log records are
marked as that node's (:func:`~rdlmpc.protocol.nodelog.speak_as`), and each heartbeat still goes out on its
node's session and key with its node's counters. Jobs run one after the other; each is a few puts and dict
reads, and none may block (the callbacks they call only put on queues).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable

from .nodelog import speak_as

log = logging.getLogger("rdlmpc")

#: Seconds a job may be run early so that the jobs due together run in one wake-up (grid points of two periods
#: differ by rounding only).
COALESCE = 1e-3


class Job:
    """A periodic job of :class:`Periodic`: ``fn()`` every ``period`` seconds until it returns False or
    :meth:`cancel` is called; runs marked as ``node`` (None: unmarked)."""

    def __init__(self, owner: "Periodic", period: float, fn: Callable[[], bool | None], node: str | None) -> None:
        self.owner, self.period, self.fn, self.node = owner, period, fn, node
        self.due = 0.0
        self.cancelled = False
        self._running = threading.Lock()  # held while fn runs: cancel() waits for a run in progress

    def run(self) -> None:
        with self._running:
            if self.cancelled:
                return
            previous = speak_as(self.node)
            try:
                again = self.fn()
            except Exception:  # noqa: BLE001 - one node's failing job must not end the others'
                log.exception(
                    "periodic job %s of %s failed; it stops", getattr(self.fn, "__name__", self.fn), self.node
                )
                again = False
            finally:
                speak_as(previous)
            if again is False:
                self.cancelled = True
        if self.cancelled:
            self.owner._remove(self)

    def cancel(self) -> None:
        """No run after this returns (one in progress is waited for, unless this is that run's own thread)."""
        if threading.current_thread() is self.owner._thread:
            self.cancelled = True
        else:
            with self._running:
                self.cancelled = True
        self.owner._remove(self)


class Periodic:
    """The jobs of one process and the one daemon thread that runs them (started with the first job)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._jobs: list[Job] = []
        self._thread: threading.Thread | None = None
        self._epoch = time.monotonic()
        self.wakeups = 0  #: wake-ups that ran at least one job

    def every(self, period: float, fn: Callable[[], bool | None], *, node: str | None = None) -> Job:
        """Run ``fn`` every ``period`` seconds, the first time within one period from now."""
        if not period > 0:
            raise ValueError(f"period: expected > 0, got {period}")
        job = Job(self, period, fn, node)
        with self._cv:
            job.due = self._next(period, time.monotonic())
            self._jobs.append(job)
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="periodic", daemon=True)
                self._thread.start()
            self._cv.notify()
        return job

    def _next(self, period: float, now: float) -> float:
        """The first point of ``period``'s grid after ``now``."""
        return self._epoch + (math.floor((now - self._epoch) / period + COALESCE / period) + 1) * period

    def _remove(self, job: Job) -> None:
        with self._cv:
            if job in self._jobs:
                self._jobs.remove(job)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._jobs:
                    self._cv.wait()
                now = time.monotonic()
                due = min(j.due for j in self._jobs)
                if due > now + COALESCE:
                    self._cv.wait(due - now)
                    continue
                ready = [j for j in self._jobs if j.due <= now + COALESCE]
                for j in ready:
                    j.due = self._next(j.period, now)
                self.wakeups += 1
            for j in ready:
                j.run()

    def __len__(self) -> int:
        with self._cv:
            return len(self._jobs)


#: This process's periodic jobs.
PERIODIC = Periodic()


def _forked() -> None:
    """A forked child has none of its parent's threads (nor a usable copy of its sessions): its periodic
    work starts afresh, its thread with its first job."""
    PERIODIC.__init__()  # type: ignore[misc]


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forked)

__all__ = ["COALESCE", "Job", "PERIODIC", "Periodic"]
