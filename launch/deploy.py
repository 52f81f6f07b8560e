"""``rdlmpc deploy``: the files a router of your own and its nodes need, optionally with TLS, optionally one
folder per host.

What it writes (every file 0600; passwords fresh, from :class:`~rdlmpc.protocol.security.RunSecurity`):

* ``router.json5`` and ``users.txt``: the router's config (user/password authentication, the access-control
  list of :func:`~rdlmpc.protocol.security.access_control` for any run) and its users' dictionary, named in
  ``router.json5`` by absolute path;
* ``<node>.json5`` per node (``plant``, ``recorder``, each controller, ``launcher``, ``monitor``): its own user and
  password; in ``DIR`` itself, or with ``--host NAME=NODES`` only in ``DIR/hosts/NAME/`` (the nodes no ``--host``
  names go to ``DIR/hosts/main/``), so that each machine is given only its own nodes' files;
* with ``--tls``: a CA made for this deployment (its key is never written: a node added later means a new
  ``deploy``), the router's certificate (its ``subjectAltName`` lists ``--address``, plus ``127.0.0.1`` and
  ``localhost``) and one client certificate per node (common name = the node's user). Certificates and keys are
  inlined (base64, Zenoh's ``*_base64`` keys of ``transport/link/tls``) into the 0600 JSON5 files that use them, so
  each node's file is the one file its machine needs; ``ca.pem`` is written for inspection (public). The router's
  access-control subjects then also name each node's certificate (:func:`bind_certificates`).

Certificates are made with the ``cryptography`` package (ECDSA P-256, SHA-256); no openssl, no crypto of our own.
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..plant.validate import ConfigError
from ..protocol.hosting import host_user
from ..protocol.keys import agent_node
from ..protocol.security import (
    PASSWORD_BYTES,
    RunSecurity,
    access_control,
    host_router_access_control,
    router_user,
)

#: A host's folder name: letters, digits, ``.``, ``_``, ``-`` (it becomes ``DIR/hosts/NAME``).
HOST_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
#: The folder of the nodes that no ``--host`` names.
MAIN_HOST = "main"
#: Names the router's certificate always carries, so that a node on the router's own machine can use loopback.
LOOPBACK_NAMES = ("127.0.0.1", "localhost")
#: Clock skew between machines tolerated at the start of a certificate's validity.
NOT_BEFORE_SKEW = dt.timedelta(minutes=10)
#: Default validity of the certificates, days.
DEFAULT_DAYS = 365


def _private(path: Path, text: str) -> Path:
    """Write ``text`` readable by this user only (mode 0600 from creation, not chmod after)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its mode through O_TRUNC
    return path


def _b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode("ascii")


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key, PEM."""

    cert: bytes
    key: bytes = b""


class Authority:
    """A CA held in memory only: it signs the router's and the nodes' certificates, then is dropped."""

    def __init__(self, days: int = DEFAULT_DAYS, name: str = "rdlmpc deploy CA") -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        if days < 1:
            raise ConfigError(f"--days: expected at least 1, got {days}")
        self._x509, self._hashes, self._ec, self._oid = x509, hashes, ec, NameOID
        self.days = days
        self._key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        now = dt.datetime.now(dt.timezone.utc)
        ski = x509.SubjectKeyIdentifier.from_public_key(self._key.public_key())
        self._cert = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(subject)
            .public_key(self._key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - NOT_BEFORE_SKEW)
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=False,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=True,
                    crl_sign=True,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(ski, critical=False)
            .sign(self._key, hashes.SHA256())
        )

    @property
    def pem(self) -> bytes:
        from cryptography.hazmat.primitives.serialization import Encoding

        return self._cert.public_bytes(Encoding.PEM)

    def issue(self, common_name: str, names: tuple[str, ...]) -> Issued:
        """A certificate for ``common_name`` with ``names`` (IP addresses or DNS names) as its ``subjectAltName``,
        for TLS server and client authentication, and its fresh key."""
        from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat
        from cryptography.x509.oid import ExtendedKeyUsageOID

        x509 = self._x509
        key = self._ec.generate_private_key(self._ec.SECP256R1())
        alt: list[Any] = []
        for n in names:
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(n)))
            except ValueError:
                alt.append(x509.DNSName(n))
        now = dt.datetime.now(dt.timezone.utc)
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(self._oid.COMMON_NAME, common_name)]))
            .issuer_name(self._cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - NOT_BEFORE_SKEW)
            .not_valid_after(now + dt.timedelta(days=self.days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self._key.public_key()), critical=False)
            .sign(self._key, self._hashes.SHA256())
        )
        return Issued(
            cert.public_bytes(Encoding.PEM), key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
        )


def router_tls(ca: bytes, router: Issued) -> dict[str, Any]:
    """The router's ``transport/link/tls``: its certificate, and mutual TLS (clients need one of this CA)."""
    return {
        "root_ca_certificate_base64": _b64(ca),
        "listen_certificate_base64": _b64(router.cert),
        "listen_private_key_base64": _b64(router.key),
        "enable_mtls": True,
    }


def node_tls(ca: bytes, node: Issued) -> dict[str, Any]:
    """A node's ``transport/link/tls``: trust this CA (which checks the router's name), present its certificate."""
    return {
        "root_ca_certificate_base64": _b64(ca),
        "connect_certificate_base64": _b64(node.cert),
        "connect_private_key_base64": _b64(node.key),
        "enable_mtls": True,
    }


def bind_certificates(acl: dict[str, Any]) -> dict[str, Any]:
    """``acl`` with each subject matched by its user *and* the common name of its client certificate (Zenoh
    matches a subject when every property it lists matches): a node's rights need both its password and its
    certificate, so one node's certificate with another's password gets nobody's rights."""
    return {**acl, "subjects": [{**s, "cert_common_names": list(s["usernames"])} for s in acl["subjects"]]}


def parse_hosts(specs: list[str] | None, nodes: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """``--host NAME=NODE,NODE,...`` (a node by name, or a link number for its agent) -> host -> its nodes.

    Each node on at most one host; the nodes no host names are on :data:`MAIN_HOST`. ``{}`` without ``--host``.
    """
    if not specs:
        return {}
    hosts: dict[str, list[str]] = {}
    owner: dict[str, str] = {}
    for spec in specs:
        name, sep, listed = spec.partition("=")
        if not sep or not HOST_NAME.fullmatch(name) or not listed:
            raise ConfigError(f"--host: expected NAME=NODE[,NODE...] (e.g. b=agent-2,agent-3 or b=2,3), got {spec!r}")
        for token in listed.split(","):
            node = agent_node(int(token)) if token.isdigit() else token
            if node not in nodes:
                raise ConfigError(f"--host {name}: {token!r} is no node of this config (nodes: {', '.join(nodes)})")
            if node in owner:
                raise ConfigError(f"--host: {node} is given to both {owner[node]} and {name}")
            owner[node] = name
            hosts.setdefault(name, []).append(node)
    rest = [n for n in nodes if n not in owner]
    if rest:
        hosts.setdefault(MAIN_HOST, []).extend(rest)
    return {h: tuple(ns) for h, ns in hosts.items()}


def router_files(host: str) -> tuple[str, str]:
    """The names of the files of host ``host``'s own router in ``DIR/hosts/<host>/``: its config and its users."""
    user = router_user(host)
    return f"{user}.json5", f"{user}.users.txt"


def write_deployment(
    directory: Path,
    n_agents: int,
    central: bool,
    *,
    tls: bool = False,
    addresses: tuple[str, ...] = (),
    days: int = DEFAULT_DAYS,
    hosts: list[str] | None = None,
) -> list[Path]:
    """Write the router's files and each node's (see the module's docstring); the paths written."""
    directory = Path(directory).resolve()
    nodes = RunSecurity.generate("*", n_agents, central, directory).passwords  # plant, recorder, ..., monitor
    where = parse_hosts(hosts, tuple(nodes))
    daemons = tuple(h for h in where if h != MAIN_HOST)  # each named host's `rdlmpc host` has a user of its own
    sec = RunSecurity.generate("*", n_agents, central, directory, hosts=daemons)
    # each named host's own router (`rdlmpc run --router-per-host`) logs in to this one as router-<host>
    routers = {router_user(h): secrets.token_urlsafe(PASSWORD_BYTES) for h in daemons}
    folder = {n: directory / "hosts" / h for h, ns in where.items() for n in ns} if where else {}
    folder.update({host_user(h): directory / "hosts" / h for h in daemons})
    authority = Authority(days) if tls else None
    users = directory / "users.txt"
    logins = {**sec.passwords, **routers}
    written = [_private(users, "".join(f"{u}:{p}\n" for u, p in logins.items()))]
    router: dict[str, Any] = {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
        "access_control": access_control("*", n_agents, central, daemons, {h: where[h] for h in daemons}),
    }
    names = tuple(dict.fromkeys((*addresses, *LOOPBACK_NAMES)))
    if authority is not None:
        router["transport"]["link"] = {"tls": router_tls(authority.pem, authority.issue("router", names))}
        router["access_control"] = bind_certificates(router["access_control"])
        ca = directory / "ca.pem"
        ca.write_bytes(authority.pem)
        written.append(ca)
    how = (
        f"rdlmpc router --listen tls/<address>:7447 --zenoh-config router.json5 (the certificate names "
        f"{', '.join(names)})"
        if tls
        else "rdlmpc router --host <address> --zenoh-config router.json5"
    )
    written.append(
        _private(
            directory / "router.json5", f"// {how} (generated by rdlmpc deploy)\n" + json.dumps(router, indent=1) + "\n"
        )
    )
    scheme = "tls" if tls else "tcp"
    for name, password in sec.passwords.items():
        node: dict[str, Any] = {"transport": {"auth": {"usrpwd": {"user": name, "password": password}}}}
        if authority is not None:
            node["transport"]["link"] = {"tls": node_tls(authority.pem, authority.issue(name, (name,)))}
        written.append(
            _private(
                folder.get(name, directory) / f"{name}.json5",
                f"// the {name} node: --connect {scheme}/<router address>:7447 "
                f"--zenoh-config {name}.json5\n" + json.dumps(node, indent=1) + "\n",
            )
        )
    for h in daemons:
        written += _host_router(
            directory / "hosts" / h, h, routers[router_user(h)], where[h], sec, n_agents, central, authority
        )
    return written


def _host_router(
    folder: Path,
    host: str,
    password: str,
    nodes: tuple[str, ...],
    sec: RunSecurity,
    n_agents: int,
    central: bool,
    authority: Authority | None,
) -> list[Path]:
    """The files of ``host``'s own router: its config (its login to the main router, as ``router-<host>`` and,
    with TLS, with a certificate of that name; its clients' dictionary, named relative to the config; the
    access-control list of :func:`~rdlmpc.protocol.security.host_router_access_control`) and that dictionary
    (only ``nodes``' users, the host's own)."""
    user = router_user(host)
    conf_name, users_name = router_files(host)
    scheme = "tls" if authority is not None else "tcp"
    conf: dict[str, Any] = {
        "transport": {"auth": {"usrpwd": {"user": user, "password": password, "dictionary_file": users_name}}},
        "access_control": host_router_access_control("*", n_agents, central, host, nodes, scheme),
    }
    if authority is not None:
        conf["transport"]["link"] = {"tls": node_tls(authority.pem, authority.issue(user, (user,)))}
    head = (
        f"// the router of host {host} (rdlmpc run --router-per-host sends it to that host's daemon), or by hand: "
        f"rdlmpc router --listen unixsock-stream/<socket> --connect {scheme}/<router address>:7447 "
        f"--zenoh-config {conf_name} ({users_name} beside it)\n"
    )
    return [
        _private(folder / conf_name, head + json.dumps(conf, indent=1) + "\n"),
        _private(folder / users_name, "".join(f"{n}:{sec.passwords[n]}\n" for n in nodes)),
    ]


#: The schemes a deployment's router listens on: plain TCP (passwords only) or TLS (``deploy --tls``).
ROUTER_SCHEMES = ("tcp", "tls")
#: Addresses that listen on every interface: nobody connects to them, this machine's nodes use loopback.
UNSPECIFIED = ("0.0.0.0", "::")


def _host_port(endpoint: str, flag: str) -> tuple[str, str, str]:
    """``tls/10.0.0.1:7447`` -> ``("tls", "10.0.0.1", "7447")`` (``[::1]:7447`` -> ``"::1"``), or one line."""
    scheme, _, rest = endpoint.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = address.rpartition(":")
    if scheme not in ROUTER_SCHEMES or not sep or not host or not port.isdigit():
        raise ConfigError(f"{flag}: expected tcp/ADDRESS:PORT or tls/ADDRESS:PORT, got {endpoint!r}")
    return scheme, host.removeprefix("[").removesuffix("]"), port


def _certificate_names(router: Path) -> tuple[str, ...] | None:
    """The names (``subjectAltName``: IP addresses and DNS names) of the certificate ``router``'s config listens
    with, or None when it has none (a deployment without TLS)."""
    import zenoh
    from cryptography import x509

    try:
        conf = zenoh.Config.from_file(str(router))
    except zenoh.ZError as exc:
        from .inputs import one_line

        raise ConfigError(f"--deploy: {router}: {one_line(str(exc))}") from None
    # each key read alone: Zenoh leaves the inlined (secret) ones out of the whole section's JSON
    inline, path = (
        json.loads(conf.get_json(f"transport/link/tls/{k}"))
        for k in ("listen_certificate_base64", "listen_certificate")
    )
    if inline:
        pem = base64.b64decode(inline)
    elif path:
        try:
            pem = Path(path).read_bytes()
        except OSError as exc:
            raise ConfigError(
                f"--deploy: {router}: cannot read its certificate {path}: {exc.strerror or exc}"
            ) from None
    else:
        return None
    try:
        alt = x509.load_pem_x509_certificate(pem).extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except (ValueError, x509.ExtensionNotFound) as exc:
        raise ConfigError(f"--deploy: {router}: the router's certificate names no address ({exc})") from None
    ips = [str(a) for a in alt.value.get_values_for_type(x509.IPAddress)]
    return (*ips, *alt.value.get_values_for_type(x509.DNSName))


def _named(host: str, names: tuple[str, ...]) -> bool:
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host.lower() in (n.lower() for n in names)
    return any(n == str(ip) for n in names)


def router_endpoint(directory: Path, listen: str) -> str:
    """``rdlmpc run --listen ENDPOINT --deploy DIR``, checked before anything starts: ``DIR/router.json5`` exists,
    ``ENDPOINT``'s scheme is the deployment's (``tls/`` for one with certificates, whose access-control subjects
    need a client certificate; ``tcp/`` without) and a TLS address is one the router's certificate names (the
    nodes check it). The endpoint this machine's nodes connect to: ``ENDPOINT``, or loopback for an address that
    listens on every interface (``0.0.0.0``, ``::``)."""
    scheme, host, port = _host_port(listen, "--listen")
    router = Path(directory) / "router.json5"
    if not router.is_file():
        raise ConfigError(
            f"--deploy: {directory} has no router.json5 (write one with: rdlmpc deploy --out {directory})"
        )
    names = _certificate_names(router)
    local = f"{scheme}/{LOOPBACK_NAMES[0]}:{port}" if host in UNSPECIFIED else listen
    if names is None and scheme == "tls":
        raise ConfigError(
            f"--listen {listen}: the deployment {directory} has no certificates (rdlmpc deploy --tls makes them); "
            f"listen on tcp/{host}:{port}"
        )
    if names is not None and scheme == "tcp":
        raise ConfigError(
            f"--listen {listen}: the deployment {directory} is TLS (its nodes log in with their certificates); "
            f"listen on tls/{host}:{port}"
        )
    if names is not None and not _named(_host_port(local, "--listen")[1], names):
        raise ConfigError(
            f"--listen {listen}: the router's certificate in {router} does not name {host} (it names "
            f"{', '.join(names)}); listen on one of those, or deploy again with --address {host}"
        )
    return local


def open_router(listen: list[str], zenoh_config_file: str | Path | None, connect: list[str] | None = None):
    """A Zenoh router listening on ``listen`` with ``zenoh_config_file`` (a deployment's ``router.json5``, or a
    host's ``router-<host>.json5`` with ``connect``, the router it links to): its session (``rdlmpc router
    --listen``, ``rdlmpc run --listen``); an address in use or not this machine's is one line (RunFailed), not
    Zenoh's error."""
    import zenoh

    from ..protocol.zenohcfg import router_config, users_beside
    from .inputs import RunFailed, one_line

    where = ", ".join(listen)
    try:
        conf = router_config(
            listen, zenoh_config_file=zenoh_config_file, connect=connect, extra=users_beside(zenoh_config_file)
        )
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            raise RunFailed(
                f"router: {where} is already in use (another rdlmpc router, zenohd or rmw_zenoh's "
                "router listens there); choose another port"
            ) from None
        raise RunFailed(f"router: could not listen on {where}: {one_line(text)}") from None


def deploy_command(args: Any) -> int:
    """``rdlmpc deploy``: write the files, list them, say how to start the router and the nodes."""
    from .inputs import config_from_args, output_dir

    cfg = config_from_args(args)
    out = output_dir(args.out, "--out")
    if (args.address or args.days != DEFAULT_DAYS) and not args.tls:
        raise ConfigError("--address/--days: only with --tls (they are the router certificate's names and validity)")
    files = write_deployment(
        out,
        cfg.n_agents,
        cfg.run.method.centralized,
        tls=args.tls,
        addresses=tuple(args.address or ()),
        days=args.days,
        hosts=args.host,
    )
    for f in files:
        print(f"wrote {f}")
    scheme = "tls" if args.tls else "tcp"
    start = (
        f"rdlmpc router --listen tls/<address>:7447 --zenoh-config {out / 'router.json5'}"
        if args.tls
        else f"rdlmpc router --host <address> --zenoh-config {out / 'router.json5'}"
    )
    if args.host:
        print(
            f"then either `rdlmpc host --name <host> --connect {scheme}/<address>:7447 --zenoh-config "
            f"host-<host>.json5` on each machine (that one file from {out / 'hosts'}/<host>/) and `rdlmpc run "
            f"--listen {scheme}/<address>:7447 --deploy {out} --hosts hosts.toml` here (its router included), or "
            f"start the router with: {start}, copy each {out / 'hosts'}/<host>/ to its machine and start its nodes "
            f"by hand with --zenoh-config <node>.json5"
        )
    else:
        print(
            f"start the router with: {start}; then: rdlmpc run --connect {scheme}/<address>:7447 --deploy {out} "
            f"(or, its router included, rdlmpc run --listen {scheme}/<address>:7447 --deploy {out}; or give each "
            "node its own <node>.json5 with --zenoh-config; --host NAME=NODES writes one folder per machine)"
        )
    return 0


__all__ = [
    "Authority",
    "DEFAULT_DAYS",
    "Issued",
    "MAIN_HOST",
    "deploy_command",
    "node_tls",
    "open_router",
    "router_endpoint",
    "parse_hosts",
    "router_tls",
    "write_deployment",
]
