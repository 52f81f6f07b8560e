"""Following a run once its plan (:mod:`~rdlmpc.launch.plan`) is decided: the launcher's phases
(:class:`Phases`: the recorder first, then the others, readiness, the ticks, the recorder's finish),
what it hears of the run (:class:`Feed`), the deaths and restarts it reports, and the verdict
(:class:`LaunchResult`). Each phase is a short poll on duck-typed stand-ins, so it is tested without
Zenoh or processes (``tests/test_supervision.py``).
"""

from __future__ import annotations

import queue
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import zenoh

from ..protocol.config import RunConfig
from ..protocol.keys import alive_all, events_key, plant_key
from ..protocol.messages import PlantStats, RunEvent
from ..protocol.nodes import PLANT, RECORDER
from ..protocol.peers import PeerChange, PeerMonitor
from ..protocol.security import LAUNCHER
from ..protocol.signals import shutdown_signals, signal_name
from ..protocol.zenohcfg import LivelinessWatcher
from .outages import Outage, PeerMark, mark_line, outages
from .plan import LIVE, LaunchPlan
from .progress import Progress
from .supervisor import Supervisor


@dataclass(frozen=True)
class Death:
    """A node whose end ended the run: its name and how it ended (``str``: ``"<node> (<how>)"``)."""

    node: str
    how: str

    def __str__(self) -> str:
        return f"{self.node} ({self.how})"


#: :attr:`LaunchResult.reason` of a run stopped by SIGINT or SIGTERM.
INTERRUPTED = "interrupted"


@dataclass
class LaunchResult:
    """What happened: completed or not, why, and where the recording is."""

    completed: bool
    run: str
    out: Path
    reason: str = ""
    ticks: int = 0
    deadline_misses: int = 0
    tick_walls: list[float] = field(default_factory=list)
    wall: float = 0.0
    died: list[Death] = field(default_factory=list)
    restarted: list[str] = field(default_factory=list)  #: "agent-1 (pid 123): killed by SIGKILL, restarted (1)"
    #: (seconds since launch, node, "liveliness_lost" | "heartbeat_stale" | "up")
    peer_events: list[tuple[float, str, str]] = field(default_factory=list)
    peer_marks: list[PeerMark] = field(default_factory=list)  #: the same changes with wall time and tick
    outages: list[Outage] = field(default_factory=list)  #: the marks paired, at the end (launch/outages.py)
    sent: int = 0  #: RunEvents the launcher published
    peak_rss_mb: dict[str, float] = field(default_factory=dict)  #: per process, sampled once a second
    ready_s: float = float("nan")  #: launch to every node's liveliness token

    signum: int | None = None  #: the signal that stopped it (SIGINT, SIGTERM), if one did

    @property
    def interrupted(self) -> bool:
        """Stopped by SIGINT or SIGTERM (the user's, or a supervisor's above the launcher)."""
        return self.reason == INTERRUPTED

    @property
    def exit_code(self) -> int:
        """0 completed; ``128 + signal`` stopped by one (130 for SIGINT, as a shell reports it); else 1."""
        if self.completed:
            return 0
        return 128 + (self.signum or signal.SIGINT) if self.interrupted else 1


#: Poll periods [s]: while waiting for the recorder's token (the run waits on it), and otherwise.
RECORDER_POLL = 0.02
POLL = 0.05
#: How often the children's resident memory is sampled [s].
RSS_PERIOD = 1.0
#: How long the recorder may take to finish recording once the plant is done (its token goes) [s].
RECORDER_FINISH = 15.0
#: How long it may then take to make the JSON views and close the file [s] (docs/performance.md); past
#: it the launcher's SIGINT ends the pass, the file closes without the rest (``rdlmpc views`` makes them).
RECORDER_VIEWS = 120.0


class Feed:
    """What the launcher hears of the run: the plant's stats, and the recorder's ``failed`` event.

    Zenoh callbacks (``on_stats``, ``on_failure``) take a sample; anything undecodable is dropped
    (the recorder counts it; the launcher only follows the run)."""

    def __init__(self, run: str) -> None:
        self.run = run
        self.stats: list[PlantStats] = []
        self.failures: dict[str, str] = {}  # node -> what it said when it gave up

    def on_stats(self, sample) -> None:
        try:
            self.stats.append(PlantStats.decode(sample.payload.to_bytes(), run=self.run))
        except Exception:
            pass

    def on_failure(self, sample) -> None:
        try:
            ev = RunEvent.decode(sample.payload.to_bytes(), run=self.run)
        except Exception:
            return
        if ev.event == "failed" and ev.node == RECORDER:  # its own key: only the recorder may publish it
            self.failures.setdefault(ev.node, ev.detail)


@dataclass
class Phases:
    """The launcher's phases of one run, in order: :meth:`start_recorder`, :meth:`start_the_others`,
    :meth:`wait_ready`, :meth:`run_ticks`, :meth:`let_recorder_finish`, :meth:`collect`.

    Each is a short poll on the supervisor, the liveliness watcher and the stop flag (duck-typed,
    so each phase is tested with stand-ins, without Zenoh or processes: ``tests/test_supervision.py``).
    """

    plan: LaunchPlan
    res: LaunchResult
    sup: Any  #: a Supervisor: start, poll, is_running, returncode, tail, shutdown, names, pid
    alive: Any  #: a LivelinessWatcher: .alive, .lost
    stop: Any  #: a ShutdownFlag: is_set(), wait(timeout)
    publish: Callable[[str, str], None]
    progress: bool
    ready_timeout: float
    t_start: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.ready_deadline = self.t_start + self.ready_timeout

    def over(self) -> bool:
        """Something ended the run: a stop, a death, or a reason."""
        return self.stop.is_set() or bool(self.res.died) or bool(self.res.reason)

    def all_seen(self) -> bool:
        """Every node's token seen, not seen at the same poll: a 0.5 s run can start (the plant saw
        them all), finish and take its tokens away between two polls here."""
        return self.plan.expected <= (self.alive.alive | set(self.alive.lost))

    def _wait(self, done: Callable[[], bool], period: float) -> None:
        """Poll until ``done()``, a death (collected and published), the ready deadline, or a stop."""
        while not self.stop.is_set() and not done():
            if collect_exits(self.sup, self.res, self.publish) or time.monotonic() > self.ready_deadline:
                return
            self.stop.wait(period)

    def start_recorder(self) -> None:
        """The recorder first: once its token is up, everything the others publish is recorded. The
        live view with it (not waited for: it has no token), so a viewer can connect before the run."""
        for p in self.plan.processes:
            if p.name in (RECORDER, LIVE):
                self.sup.start(p)
        if not any(p.name == RECORDER for p in self.plan.processes):
            return
        self._wait(lambda: RECORDER in self.alive.alive, RECORDER_POLL)
        if RECORDER not in self.alive.alive and not self.res.died and not self.stop.is_set():
            self.res.reason = f"recorder not ready after {self.ready_timeout:.0f} s"

    def start_the_others(self) -> None:
        if self.over():
            return
        for p in self.plan.processes:
            if p.name not in (RECORDER, LIVE):
                self.sup.start(p)

    def wait_ready(self) -> None:
        if not self.over():
            self._wait(self.all_seen, POLL)
        if self.all_seen():
            self.res.ready_s = time.monotonic() - self.t_start
            say(self.progress, f"all {len(self.plan.expected)} nodes ready in {self.res.ready_s:.1f} s")

    def run_ticks(
        self,
        stats: list[PlantStats],
        T: int,
        changes: "queue.Queue[PeerChange]",
        router_watch: Callable[[], str] | None,
        bar: Progress,
    ) -> None:
        """Follow the run until every tick ran, the plant exits, a node dies, the router is lost,
        the nodes are not ready in time, or a stop."""
        last_rss, was_ready = 0.0, False
        while not self.over():
            if self._ended(stats, T, router_watch):
                return
            _peer_changes(changes, self.res, self.publish, self.progress, self.t_start, stats)
            was_ready = was_ready or self.all_seen()
            if not was_ready and time.monotonic() > self.ready_deadline:
                self.res.reason = (
                    f"nodes not ready after {self.ready_timeout:.0f} s: {sorted(self.plan.expected - self.alive.alive)}"
                )
                return
            if time.monotonic() - last_rss > RSS_PERIOD:
                last_rss = time.monotonic()
                _sample_rss(self.sup, self.res.peak_rss_mb)
            if stats:
                bar.update(len(stats), f"deadline misses {stats[-1].deadline_misses_total}")
            self.stop.wait(POLL)

    def _ended(self, stats: list[PlantStats], T: int, router_watch: Callable[[], str] | None) -> bool:
        if len(stats) >= T:
            return True  # every tick ran: what follows is the normal shutdown
        router = "ok" if router_watch is None else router_watch()
        if router == "lost":
            self.res.reason = "lost the router (--connect): the run cannot go on without it"
            say(True, f"rdlmpc: {self.res.reason}")
            return True
        if router == "gone":
            return False  # nodes ending now end because of it (they stop themselves): wait for the verdict
        if not self.sup.is_running(PLANT):
            rc = self.sup.returncode(PLANT)
            if rc != 0:
                self.res.died.append(Death(PLANT, str(rc)))
            return True
        return collect_exits(self.sup, self.res, self.publish)

    def let_recorder_finish(self, every_tick: bool = False) -> None:
        """The plant is done (or something failed): let the recorder finish the file by itself, first the
        recording (:data:`RECORDER_FINISH`), then, once its token is gone, the views (:data:`RECORDER_VIEWS`).

        ``every_tick``: every tick ran. A signal then does not cut the file short: the run has completed,
        the launcher says so and lets the recorder finish, views included; a second signal ends the views
        (the file closes without the rest, which ``rdlmpc views`` makes afterwards)."""
        end, views = time.monotonic() + RECORDER_FINISH, False
        let_pass: int | None = None  # the signals counted when the one that passes came
        while self.sup.is_running(RECORDER) and time.monotonic() < end and not self.res.died:
            if self.stop.is_set():
                if not every_tick:
                    break
                if let_pass is None:  # the first signal since the last tick: it passes, said once
                    let_pass = self.stop.count
                    say(
                        True,
                        f"rdlmpc: {signal_name(self.stop.signum or signal.SIGINT)} after the last tick: the "
                        "run has completed; the recorder is finishing the file and its views (again to stop "
                        "the views; `rdlmpc views` makes them afterwards)",
                    )
                elif self.stop.count > let_pass:
                    say(True, "rdlmpc: the views stopped; `rdlmpc views` makes the rest from the recording")
                    break
            if not views and RECORDER not in self.alive.alive:  # recording done, session closed: the views
                end, views = time.monotonic() + RECORDER_VIEWS, True
            if self.stop.is_set():
                self.stop.wait_next(let_pass or 0, POLL)  # a set flag's wait returns at once
            else:
                self.stop.wait(POLL)
        if self.stop.is_set() and not every_tick:
            self.res.reason, self.res.signum = INTERRUPTED, self.stop.signum

    def collect(self, reports: dict) -> None:
        """The deaths the shutdown found, each with the end of its log."""
        optional = {p.name for p in self.plan.processes if not p.required}
        self.res.died.extend(deaths_at_shutdown(reports, optional, self.res.died))
        for d in self.res.died:
            say(True, f"--- {d}; last lines of its log:\n{self.sup.tail(d.node, 20)}")


def deaths_at_shutdown(reports: dict, optional: set[str], died: list[Death]) -> list[Death]:
    """The children that had failed by themselves before the shutdown (not those it had to signal),
    but the optional ones (the live view: how it ended is in its log, not the run's verdict) and
    those already reported."""
    known = {d.node for d in died}
    return [
        Death(name, rep.describe())
        for name, rep in reports.items()
        if name not in optional and name not in known and rep.returncode not in (0, None) and rep.signal_needed is None
    ]


def verdict(res: LaunchResult, stats: list[PlantStats], T: int, failures: dict[str, str]) -> LaunchResult:
    """The run's figures and whether it completed: every tick, no death, no reason; else why not."""
    res.ticks = len(stats)
    res.deadline_misses = stats[-1].deadline_misses_total if stats else 0
    res.tick_walls = [s.tick_wall for s in stats]
    res.completed = res.ticks == T and not res.died and not res.reason
    if not res.completed and not res.reason and RECORDER in failures:
        res.reason = f"the recorder stopped the run: {failures[RECORDER]}"
    if not res.completed and not res.reason:
        res.reason = (
            "a node died: " + ", ".join(map(str, res.died)) if res.died else f"only {res.ticks} of {T} ticks ran"
        )
    return res


def supervise(
    cfg: RunConfig,
    plan: LaunchPlan,
    session: zenoh.Session,
    progress: bool,
    ready_timeout: float,
    router_watch=None,
    supervisor: Callable[[Path], Any] | None = None,
) -> LaunchResult:
    """Start the run's processes and follow it to its end, in the phases of :class:`Phases`. ``supervisor``: what
    makes the supervisor from the run's folder (default :class:`Supervisor`; ``--hosts``: the launch.fleet's)."""
    T = cfg.scenario.n_ticks
    res = LaunchResult(completed=False, run=plan.run, out=plan.out)
    feed = Feed(plan.run)
    subs = [
        session.declare_subscriber(plant_key(plan.run, "stats"), feed.on_stats),
        session.declare_subscriber(events_key(plan.run, RECORDER), feed.on_failure),
    ]
    events_pub = session.declare_publisher(events_key(plan.run, LAUNCHER))
    changes: queue.Queue[PeerChange] = queue.Queue()

    def publish(event: str, detail: str, k: int | None = None) -> None:
        ev = RunEvent(run=plan.run, k=len(feed.stats) if k is None else k, node=LAUNCHER, event=event, detail=detail)
        events_pub.put(ev.encode())
        res.sent += 1

    try:
        with (
            shutdown_signals(raise_on_repeat=False) as stop,
            LivelinessWatcher(session, alive_all(plan.run)) as alive,
            PeerMonitor(session, plan.run, plan.expected, changes.put),
            (supervisor or (lambda d: Supervisor(run_dir=d)))(plan.run_dir) as sup,
        ):
            ph = Phases(plan, res, sup, alive, stop, publish, progress, ready_timeout)
            say(
                progress,
                f"run {plan.run}: {cfg.run.method}, {cfg.system_spec.name} of {cfg.n_agents} agents, "
                f"{T} ticks, {cfg.run.mode}; logs in {plan.run_dir}",
            )
            ph.start_recorder()
            ph.start_the_others()
            ph.wait_ready()
            bar = Progress(T, "tick", enabled=progress)
            ph.run_ticks(feed.stats, T, changes, router_watch, bar)
            ph.let_recorder_finish(every_tick=len(feed.stats) >= T)
            if len(feed.stats) < T:
                _peer_changes(changes, res, publish, progress, ph.t_start, feed.stats)
            reports = sup.shutdown()
            if feed.stats:
                bar.update(len(feed.stats), f"deadline misses {feed.stats[-1].deadline_misses_total}")
            bar.close()
            ph.collect(reports)
    finally:
        for s in subs:
            s.undeclare()
        events_pub.undeclare()
    res.wall = time.monotonic() - ph.t_start
    res.outages = outages(res.peer_marks, feed.stats, cfg.n_agents)
    return verdict(res, feed.stats, T, feed.failures)


def collect_exits(sup: Supervisor, res: LaunchResult, publish=lambda event, detail: None) -> bool:
    """Collect exits; a restarted agent is reported, anything else that failed ends the run."""
    for ev in sup.poll():
        if not ev.failed:
            continue
        if not ev.required:  # the live view: a viewer's trouble never ends the run
            say(True, f"{ev.describe()}; the run goes on without it; last lines of its log:\n{sup.tail(ev.name, 5)}")
            continue
        if ev.restarted:
            res.restarted.append(ev.describe())
            publish("restarted", ev.describe())
            say(True, f"{ev.describe()}")
        else:
            res.died.append(Death(ev.name, ev.describe()))
            publish("died", ev.describe())
    return bool(res.died)


def _peer_changes(
    changes: "queue.Queue[PeerChange]",
    res: LaunchResult,
    publish,
    progress: bool,
    t_start: float,
    stats: list[PlantStats],
) -> None:
    while True:
        try:
            ch = changes.get_nowait()
        except queue.Empty:
            return
        event = "up" if ch.up else ch.why
        mark = PeerMark(time.monotonic() - t_start, time.time(), ch.node, event, stats[-1].k + 1 if stats else 0)
        res.peer_events.append((mark.t, ch.node, event))
        res.peer_marks.append(mark)
        publish(event, ch.node, mark.tick)  # the mark as the recording keeps it (outages.recorded_marks)
        say(progress or not ch.up, mark_line(mark))


def _sample_rss(sup: Supervisor, peak: dict[str, float]) -> None:
    """Resident memory of every running child (Linux ``/proc``), keeping each one's maximum."""
    for name in sup.names:
        try:
            if not sup.is_running(name):
                continue
            with open(f"/proc/{sup.pid(name)}/status") as f:
                kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        except (OSError, StopIteration, KeyError, ValueError):
            continue  # exited in between, or not Linux
        peak[name] = max(peak.get(name, 0.0), kb / 1024.0)


def say(on: bool, text: str) -> None:
    if on:
        print(text, file=sys.stderr, flush=True)
