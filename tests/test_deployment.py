"""Deployment on several machines: credentials, access control, TLS, network namespaces.

The example configs under ``docs/deploy/`` are the ones tested: each test copies them to its
``tmp_path`` and only rewrites ``/etc/rdlmpc/`` (where the files would live on a real machine)
to that folder, and ``CHANGE-ME`` passwords to fresh random ones.

* credentials (``transport/auth/usrpwd``): a node with the right user and password opens its
  session and a pub/sub round trip works; a wrong password, an unknown user or no credentials at
  all is refused during the handshake, so ``zenoh.open`` raises ``zenoh.ZError`` ("Unable to
  connect ... Timeout!") once ``connect/timeout_ms`` is over, and ``rdlmpc agent`` exits non-zero;
* access control (``access_control``, default deny): a subscribe-only user's puts and an agent's
  puts on another link's keys are dropped by the router (the publisher gets no error);
* ``rdlmpc deploy --tls`` (launch/deploy.py): every file 0600, one folder per ``--host``, each
  certificate signed by the deployment's CA, no key but each file's own;
* TLS with client certificates (``tls/`` endpoints, ``enable_mtls``): with deploy's files and
  ``rdlmpc router --listen tls/...``, a node with its own file connects, the same credentials
  without a certificate, or with one from another CA, are refused; the file-path examples
  ``docs/deploy/tls-*.json5`` work with the same certificates as PEM files;
* many machines: the three agents each run in their own network namespace (veth to a bridge the
  test creates) and reach the plant only through the router on the bridge address; the run,
  with credentials and access control on, equals the in-process reference (needs root and
  ``ip netns``; skipped otherwise).

Every wait is bounded; every process a test starts is stopped and its log printed at the end
(pytest shows it when the test fails).
"""

from __future__ import annotations

import base64
import json
import os
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from rdlmpc.launch.deploy import write_deployment
from rdlmpc.launch.replay import summarise
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.zenohcfg import client_config, free_port, router_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import assert_matches_reference, wait_until  # noqa: E402
from _netns import Procs, ip, network_namespaces, start_router, tag_and_subnet  # noqa: E402

pytestmark = pytest.mark.network
ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "docs" / "deploy"
USERS = ("plant", "recorder", "agent-0", "agent-1", "agent-2", "monitor")
REFUSED = "Unable to connect"  # zenoh.ZError text when every handshake with the router failed


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def install_configs(dst: Path, passwords: dict[str, str] | None = None) -> dict[str, str]:
    """Copy docs/deploy/ to ``dst`` with fresh passwords; write one node file per user.

    Returns the passwords. ``dst/router.json5`` is the router's file, ``dst/<user>.json5`` the
    node file of ``<user>`` (``docs/deploy/node.json5`` with that user and password).
    """
    pw = passwords or {u: secrets.token_hex(12) for u in USERS}
    (dst / "users.txt").write_text("".join(f"{u}:{pw[u]}\n" for u in USERS))
    for name in ("router.json5", "tls-router.json5", "tls-node.json5"):
        text = (DEPLOY / name).read_text().replace("/etc/rdlmpc/", f"{dst}/")
        (dst / name).write_text(text)
    node = (DEPLOY / "node.json5").read_text()
    assert '"agent-0"' in node and '"CHANGE-ME"' in node
    for u in USERS:
        (dst / f"{u}.json5").write_text(
            node.replace('"agent-0"', json.dumps(u)).replace('"CHANGE-ME"', json.dumps(pw[u]))
        )
    return pw


def credentials_file(dst: Path, name: str, user: str | None, password: str | None) -> Path:
    """A node file with these credentials (``None``: no ``usrpwd`` section at all)."""
    f = dst / f"{name}.json5"
    auth = {} if user is None else {"usrpwd": {"user": user, "password": password}}
    f.write_text(json.dumps({"transport": {"auth": auth}}))
    return f


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        ps.close()


def session(endpoint: str, conf: Path, timeout: float = 2.0) -> zenoh.Session:
    return zenoh.open(client_config([endpoint], zenoh_config_file=conf, connect_timeout=timeout))


def refused(endpoint: str, conf: Path, timeout: float = 1.0) -> str:
    """Open a session that must be refused; return the error text."""
    with pytest.raises(zenoh.ZError) as err:  # a hang would be the test's timeout, not a wall-clock assertion
        zenoh.open(client_config([endpoint], zenoh_config_file=conf, connect_timeout=timeout)).close()
    assert REFUSED in str(err.value)
    return str(err.value)


class Inbox:
    """What a subscriber received, with a bounded wait for a given payload."""

    def __init__(self) -> None:
        self.got: list[tuple[str, str]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.got.append((str(sample.key_expr), sample.payload.to_string()))

    def wait_for(self, payload: str, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(p == payload for _, p in self.got):
                return
            time.sleep(0.02)
        pytest.fail(f"{payload!r} not received within {timeout:g}s (got {self.got})")

    def payloads(self) -> list[str]:
        return [p for _, p in self.got]


# ---------------------------------------------------------------------------
# Credentials and access control (127.0.0.1)
# ---------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_router_admits_the_right_credentials_and_refuses_others(tmp_path: Path, procs: Procs) -> None:
    pw = install_configs(tmp_path)
    # client_config keeps the file's credentials (it overrides mode, endpoints, scouting, timeout).
    conf = client_config(["tcp/127.0.0.1:1"], zenoh_config_file=tmp_path / "agent-0.json5")
    assert json.loads(conf.get_json("transport/auth/usrpwd"))["user"] == "agent-0"
    assert json.loads(conf.get_json("transport/auth/usrpwd"))["password"] == pw["agent-0"]
    assert json.loads(conf.get_json("mode")) == "client"

    endpoint = start_router(procs, tmp_path / "router.json5")
    run = f"dep{os.getpid()}"
    key = f"rdlmpc/{run}/v1/link/0/estimate"
    inbox = Inbox()
    with (
        session(endpoint, tmp_path / "agent-0.json5") as agent,
        session(endpoint, tmp_path / "monitor.json5") as monitor,
    ):
        sub = monitor.declare_subscriber(f"rdlmpc/{run}/v1/**", inbox)
        pub = agent.declare_publisher(key)
        wait_until(lambda: pub.matching_status.matching, 5, "the monitor's subscription at the agent")
        pub.put("hello")
        inbox.wait_for("hello")
        assert inbox.got == [(key, "hello")]
        sub.undeclare()

    # Wrong password, unknown user, no credentials: refused at the handshake.
    refused(endpoint, credentials_file(tmp_path, "wrong", "agent-0", pw["agent-0"] + "x"))
    refused(endpoint, credentials_file(tmp_path, "unknown", "intruder", pw["agent-0"]))
    refused(endpoint, credentials_file(tmp_path, "none", None, None))

    # A real agent process with a wrong password: exits non-zero, naming the failure.
    cfg = preset("paper").replace(run={"duration": 1.0})
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    p = procs.start(
        "bad-agent",
        "agent",
        "--config",
        str(tmp_path / "config.json"),
        "--run",
        run,
        "--connect",
        endpoint,
        "--link",
        "0",
        "--zenoh-config",
        str(tmp_path / "wrong.json5"),
    )
    assert p.wait(timeout=60) != 0
    assert REFUSED in procs.log("bad-agent")
    assert procs.p["router"].poll() is None  # the router is unaffected


@pytest.mark.timeout(120)
def test_access_control_drops_puts_a_user_is_not_allowed(tmp_path: Path, procs: Procs) -> None:
    install_configs(tmp_path)
    endpoint = start_router(procs, tmp_path / "router.json5")
    run = f"acl{os.getpid()}"
    p = f"rdlmpc/{run}/v1"
    at_plant, at_monitor = Inbox(), Inbox()
    with (
        session(endpoint, tmp_path / "plant.json5") as plant,
        session(endpoint, tmp_path / "monitor.json5") as monitor,
        session(endpoint, tmp_path / "agent-0.json5") as agent0,
        session(endpoint, tmp_path / "agent-1.json5") as agent1,
    ):
        plant.declare_subscriber(f"{p}/**", at_plant)
        monitor.declare_subscriber(f"{p}/**", at_monitor)  # a subscribe-only user may subscribe
        forged_est = agent1.declare_publisher(f"{p}/link/0/estimate")
        forged_meas = monitor.declare_publisher(f"{p}/link/0/measurement")
        real = agent0.declare_publisher(f"{p}/link/0/estimate")
        # The router forwards subscriptions to every publisher, so each sees a match ...
        for pub in (forged_est, forged_meas, real):
            wait_until(lambda pub=pub: pub.matching_status.matching, 5, f"a match for {pub.key_expr}")
        # ... but drops the puts of a user on keys no rule allows it: silently, no error.
        forged_meas.put("forged by monitor")
        forged_est.put("forged by agent-1")
        agent1.put(f"{p}/link/1/estimate", "agent-1 on its own link")
        real.put("agent-0 on its own link")
        at_plant.wait_for("agent-0 on its own link")
        at_plant.wait_for("agent-1 on its own link")
        at_monitor.wait_for("agent-0 on its own link")
        time.sleep(0.5)  # the forged puts were sent first on their sessions; give them every chance
    assert sorted(at_plant.payloads()) == ["agent-0 on its own link", "agent-1 on its own link"]
    # The monitor's own put reaches its own subscriber in-process (never through the router).
    assert "forged by agent-1" not in at_monitor.payloads()
    assert sorted(at_monitor.payloads()) == ["agent-0 on its own link", "agent-1 on its own link", "forged by monitor"]


# ---------------------------------------------------------------------------
# TLS with client certificates (127.0.0.1)
# ---------------------------------------------------------------------------


def node_file(path: Path) -> dict:
    """A JSON5 file ``rdlmpc deploy`` wrote: one ``//`` comment line, then JSON."""
    first, _, rest = path.read_text().partition("\n")
    assert first.startswith("//")
    return json.loads(rest)


def test_deploy_writes_private_files_certificates_of_its_ca_and_one_folder_per_host(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    files = write_deployment(
        tmp_path / "d", 4, False, tls=True, addresses=("10.0.0.1", "robots.lan"), hosts=["b=2,3", "a=plant,agent-0"]
    )
    d = tmp_path / "d"
    secret = [f for f in files if f.name != "ca.pem"]
    assert {oct(f.stat().st_mode & 0o777) for f in secret} == {"0o600"}
    assert {oct((d / "hosts" / h).stat().st_mode & 0o777) for h in ("a", "b", "main")} == {"0o700"}
    by_host = {h.name: sorted(f.name for f in h.iterdir()) for h in (d / "hosts").iterdir()}
    assert by_host == {
        "a": ["agent-0.json5", "host-a.json5", "plant.json5", "router-a.json5", "router-a.users.txt"],
        "b": ["agent-2.json5", "agent-3.json5", "host-b.json5", "router-b.json5", "router-b.users.txt"],
        "main": ["agent-1.json5", "launcher.json5", "monitor.json5", "recorder.json5"],
    }
    assert sorted(f.name for f in d.iterdir() if f.is_file()) == ["ca.pem", "router.json5", "users.txt"]
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().split())
    subjects = node_file(d / "router.json5")["access_control"]["subjects"]
    assert sorted(s["id"] for s in subjects) == sorted(users)
    assert all(s["cert_common_names"] == s["usernames"] == [s["id"]] for s in subjects)
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    router = node_file(d / "router.json5")["transport"]["link"]["tls"]
    assert router["enable_mtls"] is True
    cert = x509.load_pem_x509_certificate(base64.b64decode(router["listen_certificate_base64"]))
    cert.verify_directly_issued_by(ca)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert sorted(map(str, san.get_values_for_type(x509.IPAddress))) == ["10.0.0.1", "127.0.0.1"]
    assert sorted(san.get_values_for_type(x509.DNSName)) == ["localhost", "robots.lan"]
    for f in (d / "hosts").glob("*/*.json5"):
        node = node_file(f)["transport"]
        extra = {"dictionary_file": f"{f.stem}.users.txt"} if f.stem.startswith("router-") else {}
        assert node["auth"]["usrpwd"] == {"user": f.stem, "password": users[f.stem], **extra}
        tls = node["link"]["tls"]
        cert = x509.load_pem_x509_certificate(base64.b64decode(tls["connect_certificate_base64"]))
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f.stem
        assert base64.b64decode(tls["root_ca_certificate_base64"]) == (d / "ca.pem").read_bytes()
    # Each private key written is that file's own certificate's: the CA's key is in no file.
    assert "PRIVATE" not in (d / "ca.pem").read_text()
    for f, side in [(d / "router.json5", "listen"), *((f, "connect") for f in (d / "hosts").glob("*/*.json5"))]:
        tls = node_file(f)["transport"]["link"]["tls"]
        key = serialization.load_pem_private_key(base64.b64decode(tls[f"{side}_private_key_base64"]), None)
        cert = x509.load_pem_x509_certificate(base64.b64decode(tls[f"{side}_certificate_base64"]))
        assert key.public_key() == cert.public_key() != ca.public_key(), f
    with pytest.raises(ConfigError, match="agent-2 is given to both b and c"):
        write_deployment(tmp_path / "e", 4, False, hosts=["b=2", "c=agent-2"])


@pytest.mark.timeout(120)
def test_tls_router_from_deploy_admits_only_its_own_certificates(tmp_path: Path, procs: Procs) -> None:
    """``rdlmpc deploy --tls`` + ``rdlmpc router --listen tls/...``: a node with its file connects and its puts
    reach a subscriber through the access-control list; with another node's certificate its puts are dropped; the
    same credentials without a certificate, or with the certificate of another deployment's CA, are refused, and
    so is plain TCP on the TLS port."""
    d, other = tmp_path / "d", tmp_path / "other"
    write_deployment(d, 3, False, tls=True)
    write_deployment(other, 3, False, tls=True)
    agent = node_file(d / "agent-0.json5")["transport"]
    ours, theirs = agent["link"]["tls"], node_file(other / "agent-0.json5")["transport"]["link"]["tls"]
    # Both trust the router's CA and log in with agent-0's password: only the client certificate differs.
    no_cert = tmp_path / "nocert.json5"
    no_cert.write_text(
        json.dumps(
            {
                "transport": {
                    "auth": agent["auth"],
                    "link": {"tls": {"root_ca_certificate_base64": ours["root_ca_certificate_base64"]}},
                }
            }
        )
    )
    stranger = tmp_path / "stranger.json5"
    stranger.write_text(
        json.dumps(
            {
                "transport": {
                    "auth": agent["auth"],
                    "link": {"tls": {**theirs, "root_ca_certificate_base64": ours["root_ca_certificate_base64"]}},
                }
            }
        )
    )

    endpoint = f"tls/127.0.0.1:{free_port()}"
    procs.start("router", "router", "--listen", endpoint, "--zenoh-config", str(d / "router.json5"))
    procs.wait_line("router", "router listening on", timeout=30)
    key = f"rdlmpc/tls{os.getpid()}/v1/link/0/estimate"
    inbox = Inbox()
    # agent-0's password with agent-1's certificate: both valid, so it connects, but the access-control subjects
    # need the user and the certificate's common name to agree (bind_certificates): it has nobody's rights.
    mixed = tmp_path / "mixed.json5"
    mixed.write_text(
        json.dumps({"transport": {"auth": agent["auth"], "link": node_file(d / "agent-1.json5")["transport"]["link"]}})
    )
    with (
        session(endpoint, d / "monitor.json5") as monitor,
        session(endpoint, d / "agent-0.json5") as s,
        session(endpoint, mixed) as forger,
    ):
        monitor.declare_subscriber(key, inbox)
        forger.put(key, "agent-1's certificate, agent-0's password")
        pub = s.declare_publisher(key)
        wait_until(lambda: pub.matching_status.matching, 5, "the monitor's subscription")
        pub.put("over tls")
        inbox.wait_for("over tls")
        forger.put(key, "agent-1's certificate, agent-0's password")
        time.sleep(0.5)  # the forged puts were sent around the real one on their own session: every chance
    assert inbox.payloads() == ["over tls"]
    refused(endpoint, no_cert)
    refused(endpoint, stranger)
    refused(endpoint.replace("tls/", "tcp/"), d / "agent-0.json5")

    # docs/deploy/tls-*.json5, the file-path form (a CA of your own), with these certificates as PEM files.
    pw = install_configs(tmp_path)
    router_tls = node_file(d / "router.json5")["transport"]["link"]["tls"]
    pems = {
        "ca.pem": ours["root_ca_certificate_base64"],
        "node.pem": ours["connect_certificate_base64"],
        "node.key": ours["connect_private_key_base64"],
        "router.pem": router_tls["listen_certificate_base64"],
        "router.key": router_tls["listen_private_key_base64"],
    }
    (tmp_path / "tls").mkdir()
    for name, b64 in pems.items():
        (tmp_path / "tls" / name).write_bytes(base64.b64decode(b64))
    node = tmp_path / "tls-node.json5"
    assert '"CHANGE-ME"' in node.read_text()
    node.write_text(node.read_text().replace('"CHANGE-ME"', json.dumps(pw["agent-0"])))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with zenoh.open(router_config([endpoint], zenoh_config_file=tmp_path / "tls-router.json5")) as router:
        router.declare_subscriber(key, inbox)
        with session(endpoint, node) as s:
            pub = s.declare_publisher(key)
            wait_until(lambda: pub.matching_status.matching, 5, "the router's subscription")
            pub.put("over tls, file paths")
            inbox.wait_for("over tls, file paths")


# ---------------------------------------------------------------------------
# Many machines: agents in network namespaces
# ---------------------------------------------------------------------------


@pytest.fixture
def namespaces(request: pytest.FixtureRequest) -> Iterator[tuple[str, list[str]]]:
    """A bridge in the root namespace and one namespace per agent, each with a veth on it
    (tests/_netns.py). Yields (router address on the bridge, [namespace names]); everything is
    removed at the end, whatever happened."""
    tag, net = tag_and_subnet()
    with network_namespaces(tag, 3, net) as (address, names):
        yield address, names


UNREACHABLE = """
import errno, socket, sys
for addr in (("127.0.0.1", int(sys.argv[1])), ("198.51.100.1", 9)):
    s = socket.socket()
    s.settimeout(2)
    try:
        s.connect(addr)
        print("CONNECTED")
    except OSError as e:
        print(errno.errorcode.get(e.errno, str(e)))
"""


@pytest.mark.timeout(300)
def test_agents_in_network_namespaces_reach_the_plant_only_through_the_router(
    tmp_path: Path, procs: Procs, namespaces: tuple[str, list[str]]
) -> None:
    address, names = namespaces
    install_configs(tmp_path)
    cfg = preset("paper").replace(run={"duration": 2.0, "seed": 7})
    conf = tmp_path / "config.json"
    conf.write_text(json.dumps(cfg.to_dict()))
    endpoint = start_router(procs, tmp_path / "router.json5", host=address)  # credentials + access control
    run = f"ns{os.getpid()}"
    out = tmp_path / "ns.mcap"
    common = ["--config", str(conf), "--run", run, "--connect", endpoint]
    t0 = time.monotonic()
    procs.start("recorder", "record", *common, "--out", str(out), "--zenoh-config", str(tmp_path / "recorder.json5"))
    for i, ns in enumerate(names):
        procs.start(
            f"agent-{i}",
            "agent",
            *common,
            "--link",
            str(i),
            "--zenoh-config",
            str(tmp_path / f"agent-{i}.json5"),
            prefix=("ip", "netns", "exec", ns),
        )
    procs.start("plant", "plant", *common, "--zenoh-config", str(tmp_path / "plant.json5"))
    port = endpoint.rsplit(":", 1)[1]
    for i, ns in enumerate(names):
        # The agent runs inside its namespace, where the router is not on loopback and nothing
        # but the bridge's subnet is routed (connect() fails at once, no packet leaves).
        assert str(procs.p[f"agent-{i}"].pid) in ip("netns", "pids", ns).stdout.split()
        p = subprocess.run(
            ["ip", "netns", "exec", ns, sys.executable, "-c", UNREACHABLE, port],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert p.stdout.split() == ["ECONNREFUSED", "ENETUNREACH"], p.stdout + p.stderr
    assert procs.p["plant"].wait(timeout=240) == 0
    for name in ("recorder", "agent-0", "agent-1", "agent-2"):
        assert procs.p[name].wait(timeout=30) == 0, name
    print(f"run over namespaces: {time.monotonic() - t0:.1f} s wall")

    s = summarise(str(out))
    assert s.ticks == 20
    for name in ("Measurement", "Estimate", "Control", "Certificate"):
        assert s.missing[name] == 0 and s.duplicated[name] == 0, name
    assert s.deadline_misses == 0
    assert_matches_reference(out)
