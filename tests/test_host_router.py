"""A router per host (``rdlmpc deploy --host``, ``rdlmpc run --router-per-host``): the files ``deploy`` writes for
each host's own router, read back, and one pair of routers linked on loopback with them.

* The main router's access-control list has a subject ``router-<host>`` (its user, and with TLS its certificate's
  common name) that may put on the keys of that host's nodes only; the host's ``router-<host>.json5`` logs in as
  that user, names its own clients' users (that host's nodes only) beside it, and has an access-control list of its
  own: each of its nodes on its own keys, the link out to the main router by its protocol.
* Linked (in this process, no process started): a node behind each router hears the other's messages through the
  link, a node's put on keys that are not its own is dropped by the router it logs in to, and a client without
  credentials is refused by either router, so it can neither publish a measurement nor a control.
"""

from __future__ import annotations

import base64
import json
import threading
from pathlib import Path

import pytest
import zenoh

from rdlmpc.launch.deploy import write_deployment
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.hosting import host_token
from rdlmpc.protocol.keys import alive_key, link_key
from rdlmpc.protocol.security import node_keys
from rdlmpc.protocol.zenohcfg import client_config, free_port, host_router_config, router_config, wait_for_liveliness

RUN = "hr1"
#: Seconds a refused client keeps trying before ``zenoh.open`` gives up (refusal is at the handshake: at once).
REFUSED_AFTER_S = 0.5
WAIT_S = 10.0


def conf(path: Path) -> dict:
    """A JSON5 file ``rdlmpc deploy`` wrote: one ``//`` comment line, then JSON."""
    first, _, rest = path.read_text().partition("\n")
    assert first.startswith("//")
    return json.loads(rest)


def users(path: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in path.read_text().split())


def by_id(items: list[dict]) -> dict[str, dict]:
    return {i["id"]: i for i in items}


def test_deploy_gives_each_hosts_router_a_login_its_nodes_keys_and_an_acl_of_its_own(tmp_path: Path) -> None:
    d = tmp_path / "d"
    write_deployment(d, 8, False, hosts=["b=4,5,6,7"])
    main_users, b = users(d / "users.txt"), d / "hosts" / "b"
    acl = conf(d / "router.json5")["access_control"]
    rules, subjects = by_id(acl["rules"]), by_id(acl["subjects"])
    assert subjects["router-b"] == {"id": "router-b", "usernames": ["router-b"]}
    (policy,) = [p for p in acl["policies"] if p["subjects"] == ["router-b"]]
    assert policy["rules"] == ["router-b", "router-b-ready", "router-b-sees"]
    own = node_keys("*", 8, False)
    assert rules["router-b"]["key_exprs"] == [k for i in range(4, 8) for k in own[f"agent-{i}"]]
    assert rules["router-b"]["messages"] == ["put", "liveliness_token"] and rules["router-b"]["flows"] == ["ingress"]
    assert not any("measurement" in k or "/link/3/" in k for k in rules["router-b"]["key_exprs"])
    assert rules["router-b-ready"]["key_exprs"] == rules["router-b-sees"]["key_exprs"] == [host_token("b")]
    assert "router-b" in next(p for p in acl["policies"] if p["rules"] == ["subscribe", "deliver"])["subjects"]

    router_b = conf(b / "router-b.json5")
    assert router_b["transport"]["auth"]["usrpwd"] == {
        "user": "router-b",
        "password": main_users["router-b"],
        "dictionary_file": "router-b.users.txt",
    }
    # its clients are B's agents only, with the passwords of their own files
    b_users = users(b / "router-b.users.txt")
    assert sorted(b_users) == [f"agent-{i}" for i in range(4, 8)]
    for name, password in b_users.items():
        assert conf(b / f"{name}.json5")["transport"]["auth"]["usrpwd"]["password"] == password == main_users[name]
    acl_b = router_b["access_control"]
    assert acl_b["default_permission"] == "deny" and acl_b["enabled"] is True
    subjects_b = by_id(acl_b["subjects"])
    assert subjects_b.pop("upstream") == {"id": "upstream", "link_protocols": ["tcp"]}
    assert subjects_b == {n: {"id": n, "usernames": [n]} for n in b_users}
    rules_b = by_id(acl_b["rules"])
    for name in b_users:
        assert rules_b[name]["key_exprs"] == own[name] and rules_b[name]["messages"] == ["put", "liveliness_token"]
    up = rules_b["upstream"]
    assert up["key_exprs"] == ["rdlmpc/*/v1/**", "@rdlmpc_lv/*/*", host_token("b")]
    assert sorted(up["flows"]) == ["egress", "ingress"]
    assert {"rules": ["upstream"], "subjects": ["upstream"]} in acl_b["policies"]


def test_with_tls_a_hosts_router_logs_in_with_a_certificate_of_its_own_name(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    d = tmp_path / "d"
    write_deployment(d, 4, False, tls=True, addresses=("10.0.0.1",), hosts=["b=2,3"])
    subjects = by_id(conf(d / "router.json5")["access_control"]["subjects"])
    assert subjects["router-b"]["cert_common_names"] == subjects["router-b"]["usernames"] == ["router-b"]
    router_b = conf(d / "hosts" / "b" / "router-b.json5")
    assert by_id(router_b["access_control"]["subjects"])["upstream"]["link_protocols"] == ["tls"]
    tls = router_b["transport"]["link"]["tls"]
    cert = x509.load_pem_x509_certificate(base64.b64decode(tls["connect_certificate_base64"]))
    cert.verify_directly_issued_by(x509.load_pem_x509_certificate((d / "ca.pem").read_bytes()))
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "router-b"


class Inbox:
    """Payloads received, by key; :meth:`wait_for` blocks until one arrives."""

    def __init__(self) -> None:
        self.got: list[tuple[str, str]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.got.append((str(sample.key_expr), sample.payload.to_string()))
            self._cond.notify_all()

    def wait_for(self, payload: str) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: any(p == payload for _, p in self.got), WAIT_S):
                raise AssertionError(f"{payload!r} not received within {WAIT_S:g}s (got {self.got})")


@pytest.mark.network
@pytest.mark.timeout(60)
def test_two_routers_linked_carry_each_nodes_own_keys_only_and_refuse_a_client_without_credentials(
    tmp_path: Path,
) -> None:
    d = tmp_path / "d"
    write_deployment(d, 4, False, hosts=["b=2,3"])
    b = d / "hosts" / "b"
    main = f"tcp/127.0.0.1:{free_port()}"
    sock = tmp_path / "b.sock"
    at_plant, at_agent = Inbox(), Inbox()

    def client(endpoint: str, file: Path | None) -> zenoh.Session:
        return zenoh.open(client_config([endpoint], zenoh_config_file=file, connect_timeout=REFUSED_AFTER_S))

    with zenoh.open(router_config([main], zenoh_config_file=d / "router.json5")) as router_a:
        with client(main, b / "host-b.json5") as daemon:
            token = daemon.liveliness().declare_token(host_token("b"))
            with zenoh.open(host_router_config(sock, main, b / "router-b.json5")) as router_b:
                # linked: B's router sees its daemon's token, which only the main router holds (the host's readiness)
                wait_for_liveliness(router_b, host_token("b"), [""], WAIT_S)
                on_b = f"unixsock-stream/{sock}"
                with (
                    client(main, d / "hosts" / "main" / "plant.json5") as plant,
                    client(on_b, b / "agent-2.json5") as agent2,
                ):
                    plant.declare_subscriber(f"rdlmpc/{RUN}/v1/**", at_plant)
                    agent2.declare_subscriber(f"rdlmpc/{RUN}/v1/**", at_agent)
                    # each subscription is known across the link once the other side's token is seen through it
                    t2 = agent2.liveliness().declare_token(alive_key(RUN, "agent-2"))
                    tp = plant.liveliness().declare_token(alive_key(RUN, "plant"))
                    wait_for_liveliness(plant, alive_key(RUN, "agent-2"), [""], WAIT_S)
                    wait_for_liveliness(agent2, alive_key(RUN, "plant"), [""], WAIT_S)
                    # forged first, on the same session and link as the real put that follows: dropped by B's router
                    agent2.put(link_key(RUN, 2, "measurement"), "measurement forged by agent-2")
                    agent2.put(link_key(RUN, 3, "control"), "control of link 3 forged by agent-2")
                    agent2.put(link_key(RUN, 2, "control"), "agent-2's control")
                    plant.put(link_key(RUN, 2, "measurement"), "the plant's measurement")
                    at_plant.wait_for("agent-2's control")
                    at_agent.wait_for("the plant's measurement")
                    # neither router admits a client without credentials (or with a wrong password)
                    for endpoint in (main, on_b):
                        with pytest.raises(zenoh.ZError, match="Unable to connect"):
                            client(endpoint, None)
                    wrong = tmp_path / "wrong.json5"
                    wrong.write_text(
                        json.dumps({"transport": {"auth": {"usrpwd": {"user": "agent-2", "password": "x"}}}})
                    )
                    with pytest.raises(zenoh.ZError, match="Unable to connect"):
                        client(on_b, wrong)
                    t2.undeclare()
                    tp.undeclare()
            token.undeclare()
        assert not router_a.is_closed()
    plant_got = [p for _, p in at_plant.got]
    assert "agent-2's control" in plant_got
    assert not [p for p in plant_got if "forged" in p]
    assert [p for _, p in at_agent.got if p.startswith("the plant")] == ["the plant's measurement"]


def test_router_per_host_without_hosts_or_without_the_hosts_router_files_is_one_line(tmp_path: Path) -> None:
    """Checked before anything starts (``launch`` calls it first; the CLI prints a ConfigError as one line)."""
    from rdlmpc.launch.placement import HostSpec
    from rdlmpc.launch.run import host_routers

    with pytest.raises(ConfigError, match=r"^--router-per-host: needs --hosts \(or --host\) and --deploy DIR"):
        host_routers(None, {"b": HostSpec((2,))})
    old = tmp_path / "old"
    write_deployment(old, 3, False)  # made without --host: no host router's files
    with pytest.raises(ConfigError) as err:
        host_routers(old, {"b": HostSpec((2,))})
    assert str(err.value) == (
        f"--router-per-host: {old / 'hosts' / 'b'} has no router-b.json5 and router-b.users.txt (deploy again with "
        "--host b=...: it writes them)"
    )
    new = tmp_path / "new"
    write_deployment(new, 3, False, hosts=["b=2"])
    conf, users_text = host_routers(new, {"b": HostSpec((2,))})["b"]
    assert conf == (new / "hosts" / "b" / "router-b.json5").read_text() and users_text.startswith("agent-2:")
    # a placement the deployment's routers were not made for: B's router would refuse agent 1
    with pytest.raises(ConfigError) as err:
        host_routers(new, {"b": HostSpec((1, 2))})
    assert str(err.value) == (
        "--router-per-host: host b's router admits agent-2 (deploy --host b=...), not agent-1: deploy again with "
        "this placement"
    )
