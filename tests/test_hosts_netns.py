"""Many machines from one command: ``rdlmpc run --hosts`` over two network namespaces joined by a veth pair.

Machine A (``<net>.1``) runs ``rdlmpc router`` (TLS, the files of ``rdlmpc deploy --tls --host b=...``) and the
one ``rdlmpc run --hosts hosts.toml`` command, which starts the recorder, the plant and agents 0-1 there; machine
B (``<net>.2``) runs ``rdlmpc host --name b`` with its one file (``host-b.json5``), which is sent the run's config
and agents 2-3's files by the launcher and runs them. Nothing but the cable joins the two. Needs root and
``ip netns`` (skipped with the reason otherwise). N = 4 (2 + 2), not the issue's 8 + 4: the suite's budget
(docs/tutorials/many-machines.md has the N = 8 command and its figures).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from rdlmpc.launch.deploy import write_deployment
from rdlmpc.launch.replay import summarise

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference  # noqa: E402
from _netns import Procs, tag_and_subnet, veth_pair  # noqa: E402

pytestmark = [pytest.mark.network, pytest.mark.slow]
ROOT = Path(__file__).resolve().parent.parent
PORT = 7447  # the namespaces are new: nothing else listens in them
RUN_WAIT_S = 240


@pytest.fixture
def machines() -> Iterator[tuple[list[str], list[str]]]:
    tag, net = tag_and_subnet()
    with veth_pair(tag, net) as pair:
        yield pair


@pytest.mark.timeout(300)
def test_one_run_command_over_two_machines_equals_the_one_machine_run(
        tmp_path: Path, machines: tuple[list[str], list[str]]) -> None:
    (a, b), (addr_a, _) = machines
    d = tmp_path / "deploy"
    write_deployment(d, 4, False, tls=True, addresses=(addr_a,), hosts=["b=2,3"])
    # machine B gets its own file only: the agents' credentials come over the session
    only_b = tmp_path / "machine-b"
    only_b.mkdir(mode=0o700)
    (only_b / "host-b.json5").write_bytes((d / "hosts" / "b" / "host-b.json5").read_bytes())
    (tmp_path / "hosts.toml").write_text("[host.b]\nlinks = [2, 3]\n")
    endpoint = f"tls/{addr_a}:{PORT}"
    in_a, in_b = ("ip", "netns", "exec", a), ("ip", "netns", "exec", b)
    procs = Procs(tmp_path)
    try:
        procs.start("router", "router", "--listen", endpoint, "--zenoh-config", str(d / "router.json5"), prefix=in_a)
        procs.wait_line("router", "router listening on", timeout=30)
        procs.start("host-b", "host", "--name", "b", "--connect", endpoint, "--zenoh-config",
                    str(only_b / "host-b.json5"), "--dir", str(tmp_path / "b-runs"), prefix=in_b)
        out = tmp_path / "two.mcap"
        run = procs.start("run", "run", "--preset", "paper", "--agents", "4", "--duration", "1", "--seed", "3",
                          "--connect", endpoint, "--deploy", str(d), "--hosts", str(tmp_path / "hosts.toml"),
                          "--out", str(out), "--quiet", prefix=in_a)
        assert run.wait(timeout=RUN_WAIT_S) == 0, procs.log("run")
        text = procs.log("run")
        s = summarise(str(out))
        assert s.ticks == 10
        assert s.published == s.recorded and sum(s.published.values()) > 0, text
        assert sorted(s.nodes_reporting) == sorted(s.nodes_expected), text
        for name in ("Measurement", "Estimate", "Control", "Certificate"):
            assert s.missing[name] == 0 and s.duplicated[name] == 0, name
        assert_matches_reference(out, tol=0.0)  # bit for bit: the same loop, wherever its agents run
        # agents 2 and 3 ran on machine B, from the files the host was sent (its folder), and their output came back
        logs = out.with_name("two.logs") / "logs"
        for i in (2, 3):
            log = (logs / f"agent-{i}.log").read_text()
            assert str(tmp_path / "b-runs") in log and "start #0" in log, log
            assert not (logs / f"agent-{i}.pid").exists()  # no local process of that name
        assert sorted(p.name for p in (tmp_path / "b-runs").glob("*/*")) == []  # the run's files removed
    finally:
        procs.close()

