"""The launcher's phases and verdicts (``launch/phases.py``), each without Zenoh or processes: stand-ins
for the supervisor, the liveliness watcher and the stop flag."""

from __future__ import annotations

import queue
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from rdlmpc.launch.phases import Death, Feed, LaunchResult, Phases, collect_exits, deaths_at_shutdown, verdict
from rdlmpc.launch.plan import LaunchPlan
from rdlmpc.launch.progress import Progress
from rdlmpc.launch.supervisor import ChildReport, ExitEvent, ProcessSpec
from rdlmpc.protocol.messages import PlantStats, RunEvent

pytestmark = pytest.mark.timeout(30)

RUN = "rtest"


class FakeSup:
    """Records what was started; ``exits`` are handed out by ``poll`` once each."""

    def __init__(self, exits=()) -> None:
        self.started: list[str] = []
        self.exits = list(exits)
        self.running = {"plant"}
        self.names: list[str] = []

    def start(self, spec: ProcessSpec) -> int:
        self.started.append(spec.name)
        return 1

    def poll(self):
        out, self.exits = self.exits, []
        return out

    def is_running(self, name: str) -> bool:
        return name in self.running

    def returncode(self, name: str):
        return None if name in self.running else 0

    def tail(self, name: str, n: int = 20) -> str:
        return ""


class FakeAlive:
    def __init__(self) -> None:
        self.alive: set[str] = set()
        self.lost: list[str] = []


class FakeStop:
    """Never set; each ``wait`` runs ``on_wait`` (what the world does meanwhile)."""

    def __init__(self, on_wait=lambda: None) -> None:
        self.on_wait = on_wait
        self.waits = 0

    def is_set(self) -> bool:
        return False

    def wait(self, timeout: float) -> bool:
        self.waits += 1
        self.on_wait()
        return False


def plan() -> LaunchPlan:
    procs = tuple(ProcessSpec(n, ["true"], required=n != "live") for n in ("recorder", "plant", "live", "agent-0"))
    return LaunchPlan(
        run=RUN,
        config_path=Path("c.json"),
        out=Path("o.mcap"),
        run_dir=Path("."),
        processes=procs,
        expected=frozenset({"recorder", "plant", "agent-0"}),
    )


def phases(sup, alive, stop, ready_timeout: float = 60.0) -> tuple[Phases, list[tuple[str, str]]]:
    said: list[tuple[str, str]] = []
    res = LaunchResult(completed=False, run=RUN, out=Path("o.mcap"))
    return Phases(plan(), res, sup, alive, stop, lambda e, d: said.append((e, d)), False, ready_timeout), said


def test_the_recorder_and_the_live_view_start_first_and_the_others_once_its_token_is_up() -> None:
    sup, alive = FakeSup(), FakeAlive()
    stop = FakeStop(lambda: alive.alive.add("recorder"))
    ph, _ = phases(sup, alive, stop)
    ph.start_recorder()
    assert sup.started == ["recorder", "live"] and stop.waits == 1 and not ph.res.reason
    ph.start_the_others()
    assert sup.started == ["recorder", "live", "plant", "agent-0"]


def test_a_recorder_without_a_token_by_the_deadline_stops_the_run_before_the_others_start() -> None:
    sup, alive = FakeSup(), FakeAlive()
    ph, _ = phases(sup, alive, FakeStop(), ready_timeout=0.0)
    time.sleep(0.001)  # past the (zero) ready deadline
    ph.start_recorder()
    ph.start_the_others()
    assert ph.res.reason == "recorder not ready after 0 s" and sup.started == ["recorder", "live"]


def test_ready_is_every_token_seen_even_if_one_has_gone_since() -> None:
    alive = FakeAlive()
    alive.alive, alive.lost = {"recorder", "agent-0"}, ["plant"]  # the plant finished before this poll
    ph, _ = phases(FakeSup(), alive, FakeStop())
    ph.wait_ready()
    assert ph.res.ready_s >= 0.0


def test_a_restart_is_published_and_a_required_death_ends_the_run() -> None:
    restarted = ExitEvent(name="agent-0", pid=7, returncode=-9, required=True, restarted=True, restarts=1)
    died = ExitEvent(name="plant", pid=8, returncode=3, required=True, restarted=False, restarts=0)
    viewer = ExitEvent(name="live", pid=9, returncode=1, required=False, restarted=False, restarts=0)
    sup = FakeSup([restarted, viewer])
    ph, said = phases(sup, FakeAlive(), FakeStop())
    assert not collect_exits(sup, ph.res, ph.publish)
    assert ph.res.restarted == ["agent-0 (pid 7): killed by SIGKILL, restarted (1)"]
    sup.exits = [died]
    assert collect_exits(sup, ph.res, ph.publish)
    assert ph.res.died == [Death("plant", "plant (pid 8): exit 3")]
    assert [e for e, _ in said] == ["restarted", "died"]


def test_the_ticks_phase_ends_when_every_tick_ran_or_the_plant_exits() -> None:
    stats = [
        PlantStats(
            run=RUN,
            k=k,
            u_applied=[0.0],
            held=[],
            zeroed=[],
            planned=[],
            deadline_misses_total=0,
            tick_wall=0.0,
            stage_cost=0.0,
        )
        for k in range(3)
    ]
    sup = FakeSup()
    ph, _ = phases(sup, FakeAlive(), FakeStop())
    bar = Progress(3, "tick", enabled=False)
    ph.run_ticks(stats, 3, queue.Queue(), None, bar)
    assert not ph.res.died and not ph.res.reason
    sup.running = set()  # the plant exited (0) before every tick ran: over, no death
    ph.run_ticks(stats[:1], 3, queue.Queue(), None, bar)
    assert not ph.res.died and not ph.res.reason
    sup.returncode = lambda name: 3  # ... or with a failure: a death
    ph.run_ticks(stats[:1], 3, queue.Queue(), None, bar)
    assert ph.res.died == [Death("plant", "3")]


def test_the_router_lost_ends_the_run_with_its_reason() -> None:
    ph, _ = phases(FakeSup(), FakeAlive(), FakeStop())
    ph.run_ticks([], 3, queue.Queue(), lambda: "lost", Progress(3, "tick", enabled=False))
    assert ph.res.reason.startswith("lost the router")


def test_a_node_ending_while_the_router_is_gone_is_the_routers_loss_not_a_death() -> None:
    """The nodes stop themselves (SIGTERM, -15) a second after the router goes; the plant's exit can
    come before the launcher's own verdict. While its link is down the launcher waits for it."""
    sup = FakeSup([ExitEvent(name="agent-0", pid=1, returncode=-15, required=True, restarted=False, restarts=0)])
    sup.running = set()
    sup.returncode = lambda name: -15
    states = iter(["gone", "gone", "lost"])
    ph, _ = phases(sup, FakeAlive(), FakeStop())
    ph.run_ticks([], 3, queue.Queue(), lambda: next(states), Progress(3, "tick", enabled=False))
    assert ph.res.reason.startswith("lost the router") and not ph.res.died


def test_deaths_at_shutdown_are_the_unsignalled_failures_but_the_optional_and_the_known() -> None:
    def rep(name: str, rc: int, sig=None) -> ChildReport:
        return ChildReport(name=name, pid=1, returncode=rc, signal_needed=sig, restarts=0, elapsed=0.0)

    reports = {
        "recorder": rep("recorder", -9),
        "plant": rep("plant", 0),
        "agent-0": rep("agent-0", -2, "SIGINT"),
        "live": rep("live", 1),
        "agent-1": rep("agent-1", 3),
        "agent-10": rep("agent-10", 3),
    }
    got = deaths_at_shutdown(reports, {"live"}, [Death("agent-1", "exit 3")])
    assert [d.node for d in got] == ["recorder", "agent-10"]  # agent-1 is known; agent-10 is not agent-1
    assert "SIGKILL" in got[0].how and str(got[1]) == "agent-10 (agent-10 (pid 1): exit 3, already exited)"


def test_the_verdict_names_why_a_run_did_not_complete() -> None:
    def res(**kw) -> LaunchResult:
        return LaunchResult(completed=False, run=RUN, out=Path("o"), **kw)

    st = [
        PlantStats(
            run=RUN,
            k=0,
            u_applied=[0.0],
            held=[],
            zeroed=[],
            planned=[],
            deadline_misses_total=2,
            tick_wall=0.01,
            stage_cost=0.0,
        )
    ]
    ok = verdict(res(), st, 1, {})
    assert ok.completed and ok.ticks == 1 and ok.deadline_misses == 2 and ok.tick_walls == [0.01]
    assert verdict(res(), st, 2, {}).reason == "only 1 of 2 ticks ran"
    assert verdict(res(), st, 2, {"recorder": "disk full"}).reason == "the recorder stopped the run: disk full"
    assert verdict(res(died=[Death("plant", "3")]), st, 1, {}).reason == "a node died: plant (3)"


def test_the_feed_keeps_the_stats_and_only_the_recorders_failure() -> None:
    class Sample:
        def __init__(self, data: bytes) -> None:
            self.payload = type("P", (), {"to_bytes": lambda _self: data})()

    feed = Feed(RUN)
    feed.on_stats(Sample(b"\x00garbage"))
    feed.on_stats(
        Sample(
            PlantStats(
                run=RUN,
                k=0,
                u_applied=[0.0],
                held=[],
                zeroed=[],
                planned=[],
                deadline_misses_total=0,
                tick_wall=0.0,
                stage_cost=0.0,
            ).encode()
        )
    )
    feed.on_failure(Sample(RunEvent(run=RUN, k=0, node="plant", event="failed", detail="x").encode()))
    feed.on_failure(Sample(RunEvent(run=RUN, k=0, node="recorder", event="failed", detail="disk full").encode()))
    assert len(feed.stats) == 1 and feed.failures == {"recorder": "disk full"}


def test_a_signal_stops_the_whole_comparison_not_just_its_run(tmp_path: Path, monkeypatch, capsys) -> None:
    """SIGINT or SIGTERM reaches ``rdlmpc compare`` while one of its runs is going: that run ends
    ``interrupted`` and the comparison stops there with one line, exit 1, instead of going on with
    the next run (what it did before). ``launch`` is a stand-in: no process is started."""
    from rdlmpc.launch import cli, compare
    from rdlmpc.launch.phases import INTERRUPTED

    calls: list[Path] = []

    def fake_launch(cfg, path, **kw) -> LaunchResult:
        calls.append(path)
        return LaunchResult(completed=len(calls) == 1, run=RUN, out=path, reason="" if len(calls) == 1 else INTERRUPTED)

    monkeypatch.setattr(compare, "launch", fake_launch)
    # a finished run that kept its promises (compare reads its verdict after each run)
    monkeypatch.setattr(compare, "metrics", lambda *a, **kw: SimpleNamespace(failures=(), exit_code=0, failure_line=""))
    rc = cli.main(["compare", "--seeds", "3", "--methods", "d-mpc", "--out", str(tmp_path / "cmp"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(calls) == 2  # the interrupted second run is the last one
    assert err == [
        f"rdlmpc: error: compare: interrupted after 1 of 3 runs; the finished runs are in "
        f"{tmp_path / 'cmp'}/ (--reuse reads them instead of running them again)"
    ]


def test_a_run_the_machine_cannot_keep_lowers_every_controller_alike_and_nothing_else(tmp_path) -> None:
    """Admission's answer to a short CPU (launch/plan.py ``yielding_controllers``): every agent's process gets
    the same niceness in its environment, the plant (the run's clock) and the recorder none."""
    from rdlmpc.agents.node import NICENESS_ENV, REALTIME_NICENESS
    from rdlmpc.launch.plan import describe, yielding_controllers
    from rdlmpc.protocol.config import preset as named

    cfg = named("paper")
    plan = describe(cfg, tmp_path / "r.mcap", "tcp/127.0.0.1:1", run="r1")
    assert all(NICENESS_ENV not in p.env for p in plan.processes)
    lowered = yielding_controllers(plan, cfg)
    by_name = {p.name: p for p in lowered.processes}
    assert {n for n, p in by_name.items() if p.env.get(NICENESS_ENV) == str(REALTIME_NICENESS)} == {
        "agent-0",
        "agent-1",
        "agent-2",
    }
    assert NICENESS_ENV not in by_name["plant"].env and NICENESS_ENV not in by_name["recorder"].env
    assert [p.argv for p in lowered.processes] == [p.argv for p in plan.processes]
