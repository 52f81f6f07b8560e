"""Several agents in one process (``rdlmpc run --agents-per-process K``, ``agents/host.py``): how the links are
grouped and what each host is given (pure), whose log records each agent forwards (pure), one short lockstep
run with hosts of two in the secured layout, and a killed host whose agents all restart and rejoin."""

from __future__ import annotations

import logging
import signal
import sys
from pathlib import Path

import pytest

from rdlmpc.launch.plan import agent_groups, describe, host_name, yielding_controllers
from rdlmpc.launch.replay import summarise
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.messages import NodeLog, RunEvent
from rdlmpc.protocol.nodelog import NodeLogHandler, speak_as
from rdlmpc.protocol.security import CREDENTIALS_ENV, PASSWORD_ENV, USER_ENV, RunSecurity, credentials_from_env
from rdlmpc.protocol.zenohcfg import EmbeddedRouter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference, killer, launch_beside, launch_logged, stopped_counters  # noqa: E402


@pytest.mark.timeout(30)
def test_links_are_grouped_consecutively_k_to_a_process_the_last_one_holding_the_rest() -> None:
    assert agent_groups(7, 3) == [(0, 1, 2), (3, 4, 5), (6,)]
    assert agent_groups(4, 1) == [(0,), (1,), (2,), (3,)]
    assert agent_groups(3, 8) == [(0, 1, 2)]
    assert agent_groups(8, 4) == [(0, 1, 2, 3), (4, 5, 6, 7)]
    assert [i for g in agent_groups(33, 8) for i in g] == list(range(33))
    assert host_name((4, 5, 6, 7)) == "agents-4-7"
    with pytest.raises(ConfigError, match="--agents-per-process"):
        agent_groups(4, 0)


@pytest.mark.timeout(30)
def test_each_host_gets_each_of_its_agents_own_credentials_and_none_of_its_own(tmp_path: Path) -> None:
    """A host logs each agent's session in as that agent (the ACL is not widened); K = 1 is today's layout;
    a real-time run short of CPU lowers the hosts like the agents, not the plant nor the recorder."""
    from rdlmpc.agents.node import NICENESS_ENV

    cfg = preset("paper").with_agents(5)
    sec = RunSecurity.generate("r1", 5, False, tmp_path / "r.logs")
    one = describe(cfg, tmp_path / "r.mcap", "tcp/127.0.0.1:1", run="r1", security=sec)
    assert [p.name for p in one.processes] == ["recorder", "plant"] + [f"agent-{i}" for i in range(5)]
    assert not one.hosted
    plan = describe(cfg, tmp_path / "r.mcap", "tcp/127.0.0.1:1", run="r1", security=sec, agents_per_process=2)
    hosts = {p.name: p for p in plan.processes if p.name.startswith("agents-")}
    assert list(hosts) == ["agents-0-1", "agents-2-3", "agents-4-4"]
    assert plan.hosted == {
        "agents-0-1": ("agent-0", "agent-1"),
        "agents-2-3": ("agent-2", "agent-3"),
        "agents-4-4": ("agent-4",),
    }
    assert plan.expected == one.expected  # every agent still declares its own token
    for name, p in hosts.items():
        argv = list(p.argv)
        assert argv[argv.index("--links") + 1 :] == [n.split("-")[1] for n in plan.hosted[name]]
        assert USER_ENV not in p.env and PASSWORD_ENV not in p.env
        assert not any(sec.passwords[n] in v for n in plan.hosted[name] for v in p.env.values())  # a path only
        p.prepare()  # as the supervisor does before each start: the 0600 file the process reads and removes
        path = Path(p.env[CREDENTIALS_ENV])
        assert path.stat().st_mode & 0o777 == 0o600
        for node in plan.hosted[name]:
            assert credentials_from_env(dict(p.env), node) == sec.credentials(node)
        assert not path.exists()
        others = {f"agent-{i}" for i in range(5)} - set(plan.hosted[name])
        assert all(credentials_from_env(dict(p.env), node) is None for node in others)
        assert p.restart  # restarted as a whole, like an agent
    lowered = {p.name: p.env.get(NICENESS_ENV) for p in yielding_controllers(plan, cfg).processes}
    assert {n for n, v in lowered.items() if v} == set(hosts)


@pytest.mark.timeout(30)
def test_a_hosted_agents_handler_forwards_its_own_records_and_the_hosts_not_the_other_agents() -> None:
    got: dict[str, list[str]] = {"agent-0": [], "agent-1": []}
    handlers = [NodeLogHandler(n, "r", lambda m, n=n: got[n].append(m.text), own_only=True) for n in got]
    logger = logging.getLogger("rdlmpc.test_hosting")
    logger.propagate = False
    for h in handlers:
        logger.addHandler(h)
    try:
        previous = speak_as("agent-1")
        logger.warning("from agent 1")
        speak_as(previous)
        logger.warning("from the host")
    finally:
        for h in handlers:
            logger.removeHandler(h)
            h.close()  # sends what is queued
    assert got == {"agent-0": ["from the host"], "agent-1": ["from agent 1", "from the host"]}


@pytest.mark.timeout(30)
def test_a_hosts_agents_reading_the_credentials_file_together_each_get_their_own(tmp_path: Path, monkeypatch) -> None:
    """The host's agent threads open their sessions together. The first to read the 0600 file removes it;
    a second one inside the read at that moment must not record the file as empty (its session would then
    try the router without credentials until the connect timed out, as one CI run showed). The race is
    injected: the read waits, up to a bound, for the other thread to be inside it too; with the read
    serialised the other never is, and the wait is only that bound."""
    import json
    import threading

    from rdlmpc.protocol import security

    sec = RunSecurity.generate("r1", 2, False, tmp_path / "r.logs")
    plan = describe(
        preset("paper").with_agents(2),
        tmp_path / "r.mcap",
        "tcp/127.0.0.1:1",
        run="r1",
        security=sec,
        agents_per_process=2,
    )
    (host,) = [p for p in plan.processes if p.name.startswith("agents-")]
    host.prepare()
    env = dict(host.env)
    inside = threading.Barrier(2, timeout=1.0)  # the bound: 1 s, whatever the machine's load
    real_load = json.load

    def racing_load(f):
        data = real_load(f)
        try:
            inside.wait()
        except threading.BrokenBarrierError:
            pass  # the other thread is not in the read at once: the reads are serialised
        return data

    monkeypatch.setattr(security.json, "load", racing_load)
    monkeypatch.setattr(security, "_TAKEN", {})
    got: dict[str, object] = {}
    threads = [
        threading.Thread(target=lambda n=n: got.__setitem__(n, credentials_from_env(env, n)))
        for n in ("agent-0", "agent-1")
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert got == {n: sec.credentials(n) for n in ("agent-0", "agent-1")}
    assert not Path(env[CREDENTIALS_ENV]).exists()


@pytest.mark.timeout(30)
def test_a_node_whose_credentials_are_not_in_the_file_it_was_given_stops_in_one_line(
    tmp_path: Path, monkeypatch
) -> None:
    """Not a 20 s retry of a handshake the router must refuse: the transport is not even built."""
    from rdlmpc.protocol import security
    from rdlmpc.protocol.transport import NodeTransport

    sec = RunSecurity.generate("r1", 3, False, tmp_path / "r.logs")
    plan = describe(
        preset("paper"), tmp_path / "r.mcap", "tcp/127.0.0.1:1", run="r1", security=sec, agents_per_process=2
    )
    host = next(p for p in plan.processes if p.name == "agents-0-1")
    host.prepare()
    monkeypatch.setattr(security, "_TAKEN", {})
    monkeypatch.setenv(CREDENTIALS_ENV, host.env[CREDENTIALS_ENV])
    with pytest.raises(ConfigError, match=rf"^{CREDENTIALS_ENV}: .* holds no credentials for agent-2 "):
        NodeTransport("agent-2", "r1", ["tcp/127.0.0.1:1"], 3, hosted=True)
    assert NodeTransport("agent-1", "r1", ["tcp/127.0.0.1:1"], 3, hosted=True).session is None  # its own: built


@pytest.mark.network
@pytest.mark.timeout(180)
def test_hosts_of_two_record_every_tick_and_equal_the_reference_bit_for_bit(tmp_path: Path) -> None:
    """N = 4 in two hosts, lockstep, 1 s, the embedded router with its credentials and ACL: every tick
    recorded, nothing missing or lost, each agent's ``stopped`` event with its counters, and the trajectory
    equal to the in-process reference loop's with no tolerance, as the default layout is held to
    (test_runtime): lockstep is deterministic, so hosts of two equal one process per agent bit for bit, with
    co-hosted neighbours' messages handed over in process (protocol/localbus.py)."""
    cfg = preset("paper").with_agents(4).replace(run={"duration": 1.0})
    out = tmp_path / "hosted.mcap"
    res = launch_logged(cfg, out, agents_per_process=2)
    assert res.completed, res.reason
    s = summarise(str(out))
    assert s.ticks == 10 and s.deadline_misses == 0 and s.lost_messages == 0
    assert all(v == 0 for v in s.missing.values()), s.missing
    counters = stopped_counters(out)
    assert {f"agent-{i}" for i in range(4)} <= set(counters), counters
    assert all(counters[f"agent-{i}"]["sent.Control"] == 10 for i in range(4)), counters
    assert not any(v for c in counters.values() for k, v in c.items() if k.startswith("rejected")), counters
    assert set(res.peak_rss_mb) >= {"agents-0-1", "agents-2-3"}
    # co-hosted neighbours' estimates were handed over in process (agent 0's one neighbour is agent 1, agent
    # 2's are 1, remote, and 3), the remote one's over Zenoh; every one sent also reached the recorder
    local = {i: counters[f"agent-{i}"].get("in_process.Estimate", 0) for i in range(4)}
    assert local[0] == counters["agent-1"]["sent.Estimate"] and local[3] == counters["agent-2"]["sent.Estimate"]
    assert local[1] == counters["agent-0"]["sent.Estimate"] and local[2] == counters["agent-3"]["sent.Estimate"]
    assert_matches_reference(out, tol=0.0)


@pytest.mark.network
@pytest.mark.timeout(200)
def test_a_killed_host_is_restarted_and_all_its_agents_rejoin(
    tmp_path: Path, zenoh_router: EmbeddedRouter, run_id: str
) -> None:
    """SIGKILL to the host of agents 0 and 1 mid-run: the supervisor restarts it (``RDLMPC_RESTARTS`` = 1), both
    agents rejoin from the current measurement, and the run completes with every agent's ``stopped`` event."""
    # While the host is down each tick waits input_deadline for its inputs: 1 s for the 50 ticks after the kill
    # gives the restart 50 s, which a loaded machine needed (37 s at load 22); an idle one restarts in about 2.
    cfg = (
        preset("paper").with_agents(4).replace(run={"duration": 6.0, "input_deadline": 1.0, "neighbour_deadline": 0.1})
    )
    T = cfg.scenario.n_ticks
    out = tmp_path / "killed.mcap"
    kill_host, kill = killer(zenoh_router.endpoint, run_id, out, "agents-0-1", at_tick=10)
    res, _ = launch_beside(kill_host, cfg, out, connect=zenoh_router.endpoint, run=run_id, agents_per_process=2)
    print(res.restarted, res.peer_events)
    assert res.completed, res.reason
    assert any(r.startswith("agents-0-1") and "SIGKILL" in r and "restarted (1)" in r for r in res.restarted)
    lost = {node for _, node, ev in res.peer_events if ev == "liveliness_lost"}
    assert {"agent-0", "agent-1"} <= lost and not lost & {"agent-2", "agent-3"}
    evs = [m for _, _, m in read_run(str(out)).of_type(RunEvent)]
    for node in ("agent-0", "agent-1"):
        sync = [m.k for m in evs if m.node == node and m.event == "synchronised"]
        assert len(sync) == 1 and kill["k"] < sync[0] < T, (node, sync, kill)
    assert set(stopped_counters(out)) >= {f"agent-{i}" for i in range(4)}
    assert summarise(str(out)).ticks == T
    # each hosted agent's records reach its own log key only: agent-3 shares agent-2's process, not its warnings
    logs = [(m.node, m.text) for _, _, m in read_run(str(out)).of_type(NodeLog)]
    assert any(n == "agent-2" and t.startswith("peer agent-1 is down") for n, t in logs), logs
    assert not any(n == "agent-3" and "agent-1" in t for n, t in logs), logs


class _Stop:
    """The host's stop flag as the CLI's ShutdownFlag is: an event with the signal that set it."""

    def __init__(self) -> None:
        import threading

        self._event, self.signum = threading.Event(), None

    def is_set(self) -> bool:
        return self._event.is_set()

    def set(self, signum: int = signal.SIGTERM) -> None:
        self.signum = signum
        self._event.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)


class _Agent:
    def warm_up(self) -> None:
        pass


@pytest.mark.timeout(30)
@pytest.mark.parametrize("what", ["finished", "one_fails", "signal"])
def test_a_host_exits_0_when_all_finish_1_when_one_fails_and_128_plus_the_signal_when_stopped(
    monkeypatch, what: str
) -> None:
    """``run_host``'s exit code, the supervisor's cue (agents stand-ins, no Zenoh): a failing agent stops the
    others (each returns at the stop, without its ``stopped`` event), so the whole host is restarted."""
    from rdlmpc.agents import host

    stop = _Stop()
    ended: list[int] = []

    buses, turns_of = set(), set()

    def serve(cfg, agent, link, run, connect, zenoh_config, *, hosted, stop, bus, turn):
        assert hosted and bus.nodes == {"agent-0", "agent-1", "agent-2"}
        buses.add(id(bus))  # one bus for the host's agents
        turns_of.add(id(turn))  # and one turn among the three
        if what == "finished":
            return True
        if what == "one_fails" and link == 1:
            raise RuntimeError("agent 1 broke")
        if what == "signal" and link == 0:
            stop.set(signal.SIGINT)  # as the CLI's handler does in the main thread
        assert stop.wait(10), "the host never stopped its other agents"
        ended.append(link)
        return False

    monkeypatch.setattr(host, "build_agent", lambda cfg, link: _Agent())
    monkeypatch.setattr(host, "serve_agent", serve)
    monkeypatch.delenv("RDLMPC_NICENESS", raising=False)
    rc = host.run_host(preset("paper"), [0, 1, 2], "r", ["tcp/127.0.0.1:1"], [None] * 3, stop)
    assert rc == {"finished": 0, "one_fails": host.HOST_FAILED, "signal": 128 + signal.SIGINT}[what]
    assert sorted(ended) == {"finished": [], "one_fails": [0, 2], "signal": [0, 1, 2]}[what]
    assert len(buses) == 1
    assert len(turns_of) == 1
