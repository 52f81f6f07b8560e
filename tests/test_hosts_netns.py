"""Many machines from one command: ``rdlmpc run --hosts`` over two network namespaces joined by a veth pair.

Machine A (``<net>.1``) runs the one ``rdlmpc run --hosts hosts.toml --listen tls/<A>:7447 --deploy DIR`` command
(the files of ``rdlmpc deploy --tls --host b=4,5,6,7``), which opens the deployment's router and starts the
recorder, the plant and the agents no host is given there; machine B (``<net>.2``) runs ``rdlmpc host --name b``
with its one file (``host-b.json5``), which is sent the run's config and its agents' files by the launcher and
runs them. Nothing but the cable joins the two. Needs root and ``ip netns`` (skipped with the reason otherwise).
The two machines and B's daemon are made once for the module: the first test is the issue's N = 8 split 4 + 4 in
lockstep, clean; the second, with a router of its own on A (``rdlmpc router``, ``run --connect``) and N = 4 split
2 + 2 (the suite's budget), cuts B's cable, then kills B's daemon. B's daemon serves both runs, through the first
run's router going and the second's coming.
"""

from __future__ import annotations

import re
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from rdlmpc.launch.deploy import write_deployment
from rdlmpc.launch.replay import summarise

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference, wait_until  # noqa: E402
from _netns import ROUTER_WAIT_S, Procs, ip, tag_and_subnet, veth_pair  # noqa: E402

pytestmark = [pytest.mark.network, pytest.mark.slow]
ROOT = Path(__file__).resolve().parent.parent
PORT = 7447  # the namespaces are new: nothing else listens in them
RUN_WAIT_S = 240
#: How long B's cable is down: the issue's cut, longer than the heartbeat timeout (1.5 s, a stall is seen) and
#: shorter than Zenoh's lease (10 s, no session is lost).
CUT_S = 2.0
EVENT_WAIT_S = 60
#: The plant's warning for a tick on which neither of B's agents answered (plant/node.py).
BOTH_OF_B_MISSED = "no input from links [2, 3] by the deadline"


@dataclass
class Machines:
    """The two machines of the module, B's daemon up (``start_host`` starts it again); A's router is each test's."""

    tmp: Path
    deploy: Path
    endpoint: str
    in_a: tuple[str, ...]
    in_b: tuple[str, ...]
    b_dev: str  #: B's end of the cable
    procs: Procs

    def start_host(self, name: str) -> None:
        self.procs.start(
            name,
            "host",
            "--name",
            "b",
            "--connect",
            self.endpoint,
            "--zenoh-config",
            str(self.tmp / "machine-b" / "host-b.json5"),
            "--dir",
            str(self.tmp / "b-runs"),
            prefix=self.in_b,
        )

    def run(self, name: str, *args: str):
        """``rdlmpc run ... --deploy DIR`` on machine A."""
        return self.procs.start(name, "run", "--deploy", str(self.deploy), *args, prefix=self.in_a)


@pytest.fixture(scope="module")
def machines(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Machines]:
    tag, net = tag_and_subnet()
    tmp = tmp_path_factory.mktemp("hosts")
    with veth_pair(tag, net) as ((a, b), (addr_a, _)):
        d = tmp / "deploy"
        # for N = 8 with B's 4..7; the N = 4 run of the faults gives B links 2 and 3 (their files sent to it)
        write_deployment(d, 8, False, tls=True, addresses=(addr_a,), hosts=["b=4,5,6,7"])
        # machine B gets its own file only: the agents' credentials come over the session
        only_b = tmp / "machine-b"
        only_b.mkdir(mode=0o700)
        (only_b / "host-b.json5").write_bytes((d / "hosts" / "b" / "host-b.json5").read_bytes())
        (tmp / "hosts.toml").write_text("[host.b]\nlinks = [4, 5, 6, 7]\n")
        (tmp / "hosts-4.toml").write_text("[host.b]\nlinks = [2, 3]\n")
        m = Machines(
            tmp,
            d,
            f"tls/{addr_a}:{PORT}",
            ("ip", "netns", "exec", a),
            ("ip", "netns", "exec", b),
            f"rdv{tag}b",
            Procs(tmp),
        )
        try:
            m.start_host("host-b")  # before any router: it tries again until the run's router is up
            yield m
        finally:
            m.procs.close()


@pytest.mark.timeout(300)
def test_one_command_on_machine_a_runs_eight_agents_over_two_machines_as_on_one(machines: Machines) -> None:
    """The issue's target: N = 8 split 4 + 4, one command on A (its router included) and B's agents on B's own
    router (``--router-per-host``), lockstep cost equal to the one-machine run bit for bit, published = recorded."""
    m = machines
    out = m.tmp / "two.mcap"
    hosts = ("--hosts", str(m.tmp / "hosts.toml"), "--listen", m.endpoint, "--router-per-host")
    args = ("--agents", "8", "--preset", "paper", "--duration", "1", "--seed", "3", "--out", str(out))
    run = m.run("run", *hosts, *args)
    assert run.wait(timeout=RUN_WAIT_S) == 0, m.procs.log("run")
    text = m.procs.log("run")
    assert f"router listening on {m.endpoint}" in text, text
    s = summarise(str(out))
    assert s.ticks == 10
    assert s.published == s.recorded and sum(s.published.values()) > 0, text
    assert sorted(s.nodes_reporting) == sorted(s.nodes_expected), text
    for name in ("Measurement", "Estimate", "Control", "Certificate"):
        assert s.missing[name] == 0 and s.duplicated[name] == 0, name
    assert_matches_reference(out, tol=0.0)  # bit for bit: the same loop, wherever its agents run
    # agents 4 to 7 ran on machine B, from the files the host was sent (its folder), and their output came back
    logs = out.with_name("two.logs") / "logs"
    for i in (4, 5, 6, 7):
        log = (logs / f"agent-{i}.log").read_text()
        assert str(m.tmp / "b-runs") in log and "start #0" in log, log
        assert not (logs / f"agent-{i}.pid").exists()  # no local process of that name
    assert sorted(p.name for p in (m.tmp / "b-runs").glob("*/*")) == []  # the run's files removed
    # B's own router opened for the run, linked to A's, and closed with it (its socket went with the run's folder)
    assert re.search(
        rf"run \S+: its own router on \S+/router.sock, linked to {re.escape(m.endpoint)}", m.procs.log("host-b")
    )


@pytest.mark.timeout(300)
def test_a_cut_cable_then_a_killed_host_are_reported_bridged_and_the_run_completes(machines: Machines) -> None:
    """One lockstep run through both faults of the issue: B's cable down for 2 s (agents 2 and 3 stall: each
    outage reported with its times and ticks, no session lost), then B's daemon SIGKILLed (its agents die with
    it; the plant bridges links 2 and 3 on their plans; the daemon started again is prepared again and both
    agents restarted, as on one machine). ``on_control_failure = "report"``: the bridged ticks' planned inputs
    are not certified, which is the documented verdict (exit 4 by default), not what this test is about."""
    m = machines
    (m.tmp / "report.toml").write_text('[run]\non_control_failure = "report"\n')
    out = m.tmp / "faults.mcap"
    # a router of its own (the --connect form): B's daemon, which lost the first run's router, finds this one
    m.procs.start(
        "router", "router", "--listen", m.endpoint, "--zenoh-config", str(m.deploy / "router.json5"), prefix=m.in_a
    )
    m.procs.wait_line("router", "router listening on", ROUTER_WAIT_S)
    # lockstep: while a link is silent the plant waits input_deadline (2 s) per tick, so 3 s of simulated time
    # outlast both faults whatever this machine's speed
    hosts = ("--hosts", str(m.tmp / "hosts-4.toml"), "--connect", m.endpoint, "--agents", "4")
    run = m.run("faults", *hosts, "--config", str(m.tmp / "report.toml"), "--duration", "3", "--out", str(out))
    m.procs.wait_line("faults", "nodes ready", EVENT_WAIT_S)
    ip("netns", "exec", m.in_b[-1], "ip", "link", "set", m.b_dev, "down")
    time.sleep(CUT_S)  # the fault itself: the cable is down this long
    ip("netns", "exec", m.in_b[-1], "ip", "link", "set", m.b_dev, "up")
    for i in (2, 3):
        m.procs.wait_line("faults", f"agent-{i}: up at", EVENT_WAIT_S)
    plant_log = out.with_name("faults.logs") / "logs" / "plant.log"
    before = plant_log.read_text().count(BOTH_OF_B_MISSED)
    m.procs.p["host-b"].send_signal(signal.SIGKILL)
    m.procs.p["host-b"].wait(timeout=30)
    m.procs.wait_line("faults", "host b lost", EVENT_WAIT_S)
    # B comes back only once the plant has bridged a tick of its links: a restart quicker than the input
    # deadline would answer the waiting tick itself, and there would be nothing bridged to check
    wait_until(lambda: plant_log.read_text().count(BOTH_OF_B_MISSED) > before, EVENT_WAIT_S, "a tick bridged")
    m.start_host("host-b-again")
    assert run.wait(timeout=RUN_WAIT_S) == 0, m.procs.log("faults")
    text = m.procs.log("faults")
    assert "host b is back" in text, text
    s = summarise(str(out))
    assert s.ticks == 30, text
    # each agent of B: one outage for the cut (a stall: the lease outlived it) and one for the kill, with times
    # and ticks, in the launcher's last lines and in the replay alike
    for i in (2, 3):
        stalls = [o for o in s.outages if o.node == f"agent-{i}" and o.why == "heartbeat_stale"]
        lost = [o for o in s.outages if o.node == f"agent-{i}" and o.why == "liveliness_lost"]
        # (a restarted agent starved of CPU on a loaded machine may stall once more: only the first ones count)
        assert stalls and lost, (s.outages, text)
        assert stalls[0].end is not None and stalls[0].ticks[1] <= lost[0].ticks[0], s.outages
        assert lost[0].end is not None, "restarted: back before the end"  # restarted once its host was back
        assert lost[0].planned + lost[0].held > 0 and lost[0].zeroed == 0, lost[0]  # bridged on its plan
        line = re.search(
            rf"^outage: agent-{i} liveliness_lost from \S+ \(.* s after launch\) to \S+ .*ticks \d+", text, re.M
        )
        assert line is not None, text
        log = (out.with_name("faults.logs") / "logs" / f"agent-{i}.log").read_text()
        assert log.count(" start #") == 2, log  # started again by the launcher, on B
    # the rest of the run was recorded as published: B's agents' counts come from their second lives
    assert s.missing["Measurement"] == 0 and s.duplicated["Control"] == 0, text
    assert sorted(p.name for p in (m.tmp / "b-runs").glob("*/*")) == []  # the killed daemon's files removed
