"""Many machines, without processes: the hosts file and ``--host`` checked, the agents placed, the hosts' keys and
access-control rules, their messages, and the launcher's :class:`~rdlmpc.launch.fleet.Fleet` (gathering, restarts
across a lost host, the end) driven by a stand-in session (no Zenoh, no processes)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import zenoh

from rdlmpc.launch.cli import main
from rdlmpc.launch.deploy import router_endpoint, write_deployment
from rdlmpc.launch.fleet import LOST, Fleet, HostExit
from rdlmpc.launch.inputs import EXIT_HOSTS_MISSING, HostsMissing
from rdlmpc.launch.placement import (
    HostSpec,
    check_placement,
    parse_host_options,
    read_hosts_file,
    remote_processes,
)
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol import hosting
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.security import access_control


def write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "hosts.toml"
    f.write_text(text)
    return f


def test_a_hosts_file_is_read_and_every_mistake_is_one_line_naming_it(tmp_path: Path) -> None:
    f = write(tmp_path, "[host.b]\nlinks = [4, 5, 6, 7]\n[host.c]\nlinks = [1]\nagents_per_process = 2\n")
    assert read_hosts_file(f) == {"b": HostSpec((4, 5, 6, 7)), "c": HostSpec((1,), 2)}
    bad = {
        "[host.b]\nlinks = [4\n": "is not valid TOML",
        "[hosts.b]\nlinks = [4]\n": "unknown key(s) hosts",
        "[host.b]\nlink = [4]\n": "host.b.link: unknown key (known: links, agents_per_process)",
        "[host.b]\nagents_per_process = 1\n": "host.b.links: missing (required)",
        "[host.b]\nlinks = []\n": "links: expected a non-empty list",
        "[host.b]\nlinks = [true]\n": "links: expected a non-empty list",
        "[host.b]\nlinks = [1]\nagents_per_process = 0\n": "host.b.agents_per_process: expected an integer >= 1, got 0",
        '[host."b/c"]\nlinks = [1]\n': "host name 'b/c'",
        "": "names no host",
    }
    for text, what in bad.items():
        with pytest.raises(ConfigError) as err:
            read_hosts_file(write(tmp_path, text))
        assert what in str(err.value) and "\n" not in str(err.value), (text, str(err.value))
        assert str(err.value).startswith("--hosts:")
    with pytest.raises(ConfigError, match="cannot read"):
        read_hosts_file(tmp_path / "absent.toml")


def test_host_options_and_the_placement_are_checked_against_the_run() -> None:
    assert parse_host_options(["b=4-7", "c=1,3"]) == {"b": HostSpec((4, 5, 6, 7)), "c": HostSpec((1, 3))}
    for spec in ("b", "b=", "b=x", "=1", "b=1-", "b/c=1"):
        with pytest.raises(ConfigError, match="expected NAME=LINKS"):
            parse_host_options([spec])
    with pytest.raises(ConfigError, match="b is given twice"):
        parse_host_options(["b=1", "b=2"])
    cfg = preset("paper")  # three links
    assert check_placement(cfg, {"b": HostSpec((2,))}) == (0, 1)
    with pytest.raises(ConfigError, match=r"link 3 is not a link of this run \(0..2\)"):
        check_placement(cfg, {"b": HostSpec((3,))})
    with pytest.raises(ConfigError, match="link 1 is on both b and c"):
        check_placement(cfg, {"b": HostSpec((1,)), "c": HostSpec((1, 2))})
    with pytest.raises(ConfigError, match="one controller"):
        check_placement(cfg.replace(run={"method": "c-mpc"}), {"b": HostSpec((1,))})


def test_each_host_runs_its_links_one_or_k_to_a_process() -> None:
    procs = remote_processes({"b": HostSpec((7, 4, 5, 6)), "c": HostSpec((1, 2, 3), 2)}, 1, {"X": "1"}, "external")
    got = [(p.host, p.spec.name, list(p.spec.argv), p.nodes) for p in procs]
    assert got == [
        ("b", "agent-4", ["agent", "--link", "4"], ("agent-4",)),
        ("b", "agent-5", ["agent", "--link", "5"], ("agent-5",)),
        ("b", "agent-6", ["agent", "--link", "6"], ("agent-6",)),
        ("b", "agent-7", ["agent", "--link", "7"], ("agent-7",)),
        ("c", "agents-1-2", ["agents", "--links", "1", "2"], ("agent-1", "agent-2")),
        ("c", "agent-3", ["agent", "--link", "3"], ("agent-3",)),
    ]
    assert all(p.spec.restart and p.spec.env == {"X": "1", "RDLMPC_SECURITY": "external"} for p in procs)


def test_the_router_sends_a_hosts_orders_to_it_alone_and_its_reports_to_the_launcher() -> None:
    acl = access_control("*", 4, False, hosts=("b", "c"))
    rules = {r["id"]: r for r in acl["rules"]}
    policy_of = {
        s: [r for p in acl["policies"] if s in p["subjects"] for r in p["rules"]]
        for s in (x["id"] for x in acl["subjects"])
    }

    def allowed(subject: str, message: str, flow: str, key: str) -> bool:
        return any(
            message in rules[r]["messages"] and flow in rules[r]["flows"] and key in rules[r]["key_exprs"]
            for r in policy_of[subject]
        )

    order_b, report_b = hosting.order_key("b"), hosting.report_key("b")
    receive_order = [s for s in policy_of if allowed(s, "put", "egress", order_b)]
    assert receive_order == ["host-b"]  # the agents' credentials it carries reach host b only
    assert [s for s in policy_of if allowed(s, "put", "ingress", f"{hosting.HOSTS_ROOT}/*/order")] == ["launcher"]
    assert allowed("host-b", "put", "ingress", report_b) and not allowed("host-c", "put", "ingress", report_b)
    assert allowed("host-b", "liveliness_token", "ingress", hosting.host_token("b"))
    # a host daemon hears nothing of a run and may say nothing in one
    assert "subscribe" not in policy_of["host-b"] and "deliver" not in policy_of["host-b"]
    assert not any("rdlmpc/" in k for r in policy_of["host-b"] for k in rules[r]["key_exprs"])


def test_orders_and_reports_are_typed_and_a_bad_one_is_one_line() -> None:
    p = hosting.Prepare(run="r1", config={"a": 1}, zenoh={"agent-2": "{}"})
    assert hosting.decode_order(hosting.encode(p)) == p
    for data in (
        b"{",
        b'{"kind": "start"}',
        json.dumps({"type": "stop", "run": "r1", "extra": 1}).encode(),
        json.dumps({"type": "launch", "run": "r1"}).encode(),
    ):
        with pytest.raises(ValueError, match="bad order") as err:
            hosting.decode_order(data)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="host name"):
        hosting.order_key("a/b")


def test_deploy_gives_each_host_daemon_a_user_and_its_file_in_its_folder(tmp_path: Path) -> None:
    write_deployment(tmp_path, 4, False, hosts=["b=2,3"])
    users = dict(line.split(":", 1) for line in (tmp_path / "users.txt").read_text().split())
    own = json.loads((tmp_path / "hosts" / "b" / "host-b.json5").read_text().partition("\n")[2])
    assert own["transport"]["auth"]["usrpwd"] == {"user": "host-b", "password": users["host-b"]}
    assert sorted(f.name for f in (tmp_path / "hosts" / "main").iterdir()) == [
        "agent-0.json5",
        "agent-1.json5",
        "launcher.json5",
        "monitor.json5",
        "plant.json5",
        "recorder.json5",
    ]


# ---------------------------------------------------------------------------------------------------------------
# The launcher's fleet, with a stand-in session
# ---------------------------------------------------------------------------------------------------------------


class _Pub:
    def __init__(self) -> None:
        self.sent: list[hosting.Order] = []

    def put(self, data: bytes) -> None:
        self.sent.append(hosting.decode_order(data))

    def undeclare(self) -> None:
        pass


class _Session:
    """What Fleet uses of a Zenoh session: publishers, subscribers, a liveliness subscriber."""

    def __init__(self) -> None:
        self.pubs: dict[str, _Pub] = {}
        self.subs: dict[str, object] = {}

    def declare_publisher(self, key: str) -> _Pub:
        return self.pubs.setdefault(key, _Pub())

    def declare_subscriber(self, key: str, cb, history: bool = False):
        self.subs[key] = cb
        return SimpleNamespace(undeclare=lambda: None)

    def liveliness(self):
        return self

    def declare_token(self, key: str):
        self.tokens = [*getattr(self, "tokens", []), key]
        return SimpleNamespace(undeclare=lambda: None)

    def token(self, host: str, up: bool) -> None:
        kind = zenoh.SampleKind.PUT if up else zenoh.SampleKind.DELETE
        self.subs[hosting.ALL_HOSTS](SimpleNamespace(key_expr=hosting.host_token(host), kind=kind))

    def report(self, host: str, message) -> None:
        self.subs[hosting.report_key(host)](
            SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: hosting.encode(message)))
        )


def _fleet(tmp_path: Path, said: list[str]) -> tuple[Fleet, _Session]:
    s = _Session()
    remote = remote_processes({"b": HostSpec((2,))}, 1, {}, "external")
    prep = {"b": hosting.Prepare(run="r1", config={}, zenoh={"agent-2": "{}"})}
    return Fleet(s, "r1", tmp_path, remote, prep, said.append), s


def test_hosts_not_up_in_time_are_named(tmp_path: Path) -> None:
    fleet, _ = _fleet(tmp_path, [])
    with pytest.raises(HostsMissing, match=r"host\(s\) b did not show up within 0.01 s"):
        fleet.gather(0.01)
    assert EXIT_HOSTS_MISSING == 3


def test_a_lost_hosts_agents_are_restarted_when_it_is_back(tmp_path: Path) -> None:
    said: list[str] = []
    fleet, s = _fleet(tmp_path, said)
    orders = s.pubs[hosting.order_key("b")].sent
    assert s.tokens == [hosting.launcher_token("b")]  # held for host b while the run lasts
    s.token("b", True)
    s.token("c", True)  # not one of this run's hosts: said once, given nothing
    fleet.gather(1.0)
    s.report("b", hosting.Prepared(run="r1", cores=2))
    assert set(fleet.prepare(1.0)) == {"b"} and isinstance(orders[0], hosting.Prepare)
    assert any("host c is up but not one of this run's hosts" in line for line in said)
    sup = fleet.supervisor(tmp_path)
    spec = fleet.remote["agent-2"].proc.spec
    sup.start(spec)
    assert isinstance(orders[-1], hosting.Start) and orders[-1].restarts == 0 and sup.is_running("agent-2")
    s.report("b", hosting.Log(run="r1", name="agent-2", text="hello from b\n"))
    assert sup.poll() == []
    assert sup.tail("agent-2") == "hello from b\n"  # its output is in this machine's log of it
    with pytest.raises(KeyError):
        sup.pid("agent-2")  # no local pid: never sampled nor signalled here

    s.token("b", False)  # the daemon killed: its agent is lost with it, restarted when b is back
    (ev,) = sup.poll()
    assert isinstance(ev, HostExit) and ev.returncode == LOST and ev.restarted and ev.restarts == 1
    assert "the host was lost, to be restarted (1) when b is back" in ev.describe()
    n = len(orders)
    s.token("b", True)
    sup.poll()
    assert isinstance(orders[n], hosting.Prepare)  # prepared again first (a new daemon holds nothing)
    s.report("b", hosting.Prepared(run="r1", cores=2))
    sup.poll()
    assert isinstance(orders[-1], hosting.Start) and orders[-1].restarts == 1

    for k in (2, 3):  # it fails: restarted as the local supervisor restarts, at most max_restarts times
        s.report("b", hosting.Exited(run="r1", name="agent-2", returncode=1))
        (ev,) = sup.poll()
        assert ev.restarted and orders[-1].restarts == k
    s.report("b", hosting.Exited(run="r1", name="agent-2", returncode=1))
    (ev,) = sup.poll()
    assert not ev.restarted and not sup.is_running("agent-2") and sup.returncode("agent-2") == 1

    s.report("b", hosting.Stopped(run="r1", codes={"agent-2": (1, "")}))
    s.report("b", hosting.Exited(run="other", name="agent-2", returncode=9))  # another run's: not ours
    reports = sup.shutdown()
    assert isinstance(orders[-1], hosting.Stop)
    assert reports["agent-2"].returncode == 1 and reports["agent-2"].signal_needed is None
    assert sup.shutdown() is reports  # once


def test_run_with_a_bad_hosts_file_or_without_a_router_of_its_own_is_one_line(tmp_path: Path, capsys) -> None:
    f = write(tmp_path, "[host.b]\nlinks = [9]\n")
    assert main(["run", "--hosts", str(f), "--out", str(tmp_path / "x.mcap")]) == 2
    assert capsys.readouterr().err.strip() == (
        "rdlmpc: error: --hosts: host b: link 9 is not a link of this run (0..2)"
    )
    assert main(["run", "--host", "b=2", "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rdlmpc: error: --hosts: needs --deploy DIR and a router the hosts reach") and "\n" not in err
    assert "--listen ENDPOINT" in err and "the embedded one" in err  # how, and why the run's own router cannot
    assert not (tmp_path / "x.mcap").exists()


def test_run_listen_refuses_what_the_deployment_cannot_serve_in_one_line(tmp_path: Path, capsys) -> None:
    """``rdlmpc run --listen``: every bad combination, and an address the router's certificate does not name, is
    one line before anything starts (no recording, no lock, no router)."""
    tls, plain = tmp_path / "tls", tmp_path / "plain"
    write_deployment(tls, 3, False, tls=True, addresses=("10.0.0.1", "robot-a.lan"), hosts=["b=2"])
    write_deployment(plain, 3, False)
    out = ["--out", str(tmp_path / "x.mcap")]
    cases = [
        (["--listen", "tls/10.0.0.1:7447"], "--listen: needs --deploy DIR (the router starts from DIR/router.json5"),
        (
            ["--listen", "tls/10.0.0.1:7447", "--connect", "tls/10.0.0.1:7447", "--deploy", str(tls)],
            "--listen: not with --connect",
        ),
        (["--listen", "tls/10.0.0.1:7447", "--deploy", str(tls), "--insecure"], "--listen: not with --insecure"),
        (
            ["--listen", "tls/10.0.0.1:7447", "--deploy", str(tls), "--zenoh-config", str(tls / "router.json5")],
            "--zenoh-config: not with --listen",
        ),
        (["--listen", "udp/10.0.0.1:7447", "--deploy", str(tls)], "--listen: expected tcp/ADDRESS:PORT or tls/"),
        (
            ["--listen", "tls/10.0.0.2:7447", "--deploy", str(tls)],
            f"--listen tls/10.0.0.2:7447: the router's certificate in {tls / 'router.json5'} does not name "
            "10.0.0.2 (it names 10.0.0.1, 127.0.0.1, robot-a.lan, localhost); listen on one of those, or deploy "
            "again with --address 10.0.0.2",
        ),
        (["--listen", "tcp/10.0.0.1:7447", "--deploy", str(tls)], "the deployment " + str(tls) + " is TLS"),
        (["--listen", "tls/10.0.0.1:7447", "--deploy", str(plain)], f"the deployment {plain} has no certificates"),
        (["--listen", "tls/10.0.0.1:7447", "--deploy", str(tmp_path)], f"--deploy: {tmp_path} has no router.json5"),
        (["--deploy", str(tls)], "--deploy: only with --connect or --listen"),
    ]
    for args, said in cases:
        assert main(["run", "--agents", "3", *args, *out]) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("rdlmpc: error: ") and said in err and err.count("\n") == 1, (args, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain", "tls"]
    # what the certificate names is taken; every interface is reached here by loopback, which it always names
    assert router_endpoint(tls, "tls/robot-a.lan:7447") == "tls/robot-a.lan:7447"
    assert router_endpoint(tls, "tls/0.0.0.0:7447") == "tls/127.0.0.1:7447"
    assert router_endpoint(plain, "tcp/10.0.0.9:7447") == "tcp/10.0.0.9:7447"  # no certificate: any address


def test_a_host_daemon_with_a_bad_name_or_router_is_one_line(capsys) -> None:
    assert main(["host", "--name", "a/b", "--connect", "tcp/127.0.0.1:7447"]) == 2
    assert capsys.readouterr().err.strip() == (
        "rdlmpc: error: --name: host name 'a/b': expected letters, digits, "
        "'.', '_', '-' (at most 63), starting with a letter or digit"
    )
    assert main(["host", "--name", "b", "--connect", "10.0.0.1:7447"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rdlmpc: error: --connect") and "\n" not in err
