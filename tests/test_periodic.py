"""The process's one periodic thread (protocol/periodic.py): jobs of one period share their wake-ups, a job runs
as its node, stops when it says so, and none runs after its cancel returns. Pure: no network."""

from __future__ import annotations

import threading

import pytest

from rdlmpc.protocol.nodelog import speaker
from rdlmpc.protocol.periodic import Periodic

#: runs of each job the tests wait for
RUNS = 6
#: seconds a test waits for those runs at most (the test's own bound, not a measured figure)
WAIT = 20.0


def _counting(done: threading.Event, runs: list[str | None], n: int = RUNS):
    def fn() -> bool:
        runs.append(speaker())
        if len(runs) >= n:
            done.set()
        return True

    return fn


@pytest.mark.timeout(60)
def test_jobs_of_one_period_and_of_its_multiples_share_their_wake_ups() -> None:
    p = Periodic()
    dones, runs = [], []
    for i in range(8):  # eight nodes' peer checks, made one after the other
        done, r = threading.Event(), []
        p.every(0.05, _counting(done, r), node=f"agent-{i}")
        dones.append(done)
        runs.append(r)
    slow_done, slow = threading.Event(), []
    p.every(0.25, _counting(slow_done, slow, 2), node="agent-0")  # a heartbeat: on every fifth wake-up
    for d in (*dones, slow_done):
        assert d.wait(WAIT)
    most = max(len(r) for r in runs)
    # one wake-up per grid point for all nine jobs: 8 x 6 + 2 runs in about 6 wake-ups, not 50
    assert p.wakeups <= most + 1, (p.wakeups, [len(r) for r in runs])
    assert all(set(r) == {f"agent-{i}"} for i, r in enumerate(runs))  # each ran as its own node
    assert set(slow) == {"agent-0"}


@pytest.mark.timeout(60)
def test_a_job_that_says_false_stops_and_a_cancelled_one_never_runs_again() -> None:
    p = Periodic()
    once: list[int] = []
    p.every(0.02, lambda: once.append(1) or False)
    running, release, ran = threading.Event(), threading.Event(), []

    def slow() -> bool:
        ran.append(1)
        running.set()
        release.wait(WAIT)
        return True

    job = p.every(0.02, slow)
    assert running.wait(WAIT)
    cancelled = threading.Event()
    canceller = threading.Thread(target=lambda: (job.cancel(), cancelled.set()))
    canceller.start()
    assert not cancelled.wait(0.2)  # waits for the run in progress
    release.set()
    assert cancelled.wait(WAIT)
    canceller.join()
    count = len(ran)
    tick_done, ticks = threading.Event(), []
    p.every(0.02, _counting(tick_done, ticks, 3))  # three more grid points pass
    assert tick_done.wait(WAIT)
    assert len(ran) == count >= 1 and once == [1]  # none after cancel() returned
    assert len(p) == 1  # only the last job is left


@pytest.mark.timeout(60)
def test_a_forked_child_runs_its_own_jobs() -> None:
    """The process's periodic thread does not survive a fork: the child's first job starts its own."""
    import os

    from rdlmpc.protocol.periodic import PERIODIC

    job = PERIODIC.every(60.0, lambda: True)  # the parent's thread exists
    try:
        pid = os.fork()
        if pid == 0:  # the child: a job must run here within its wait
            done = threading.Event()
            PERIODIC.every(0.02, lambda: done.set() or False)
            os._exit(0 if done.wait(WAIT) else 1)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
    finally:
        job.cancel()
