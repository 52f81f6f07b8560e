"""Who may say what in a run: per-run credentials and the router's access-control list, Zenoh's own.

``rdlmpc run`` secures its embedded router by default, with Zenoh's mechanisms only (no
home-made crypto): user/password authentication (``transport/auth/usrpwd``), one user per node,
passwords drawn per run (:func:`secrets.token_urlsafe`), and an access-control list (``access_control``)
that denies by default and lets each node publish on its own keys only:

* ``agent-i``: ``link/i/{estimate,plan,control,certificate,heartbeat}``;
* ``plant``: ``link/*/measurement`` and ``plant/**`` (truth, stats, heartbeat);
* ``central``: ``link/*/control`` and ``central/**``;
* ``recorder``: its heartbeat;
* every node: its own ``node/<name>/**`` (events, heartbeat, log records) and its liveliness token
  ``@rdlmpc_lv/<run>/<name>``;
* ``monitor`` (a viewer: Foxglove bridge, a notebook): subscribe only.

Every authenticated user may subscribe, query liveliness and be sent what others publish. A
client without credentials is refused at the session handshake; so it can neither subscribe nor
publish. The launcher itself uses the router's own in-process session, which the list does not
govern: it alone may publish the launcher's events. Since every key names its sender (an event
travels on ``node/<name>/events``), a receiver knows who sent a message from the key, and the
list is what makes the key true; the transport also rejects a message whose content names
another node than its key.

The credentials reach each node process in a 0600 file in the run's own directory (0700), written
by the launcher before each start of the process (restarts included, :meth:`RunSecurity.prepare`)
and named in its environment (:data:`CREDENTIALS_ENV`: a path, not a secret); the node reads it and
removes it as it starts (:func:`credentials_from_env`), so its credentials are not in its environment
(``/proc/<pid>/environ``, readable by every process of the same user) nor on disk for its lifetime.
The router's user file is written 0600 in the run's directory and removed at the end of the run
(:meth:`RunSecurity.remove`). ``--insecure`` turns all of this off; the launcher and the recording
then say so. :data:`USER_ENV` and :data:`PASSWORD_ENV` are still read when no file is named, for a
node started by hand against a router of your own.

The same list, for any system, is what ``rdlmpc deploy`` writes for a router of your own
(``--connect``): :func:`deployment_files`.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .hosting import check_host_name, host_rules, host_token, host_user
from .keys import LIVELINESS_ROOT, ROOT, VERSION_CHUNK, agent_node
from .nodes import node_names

#: Environment variables that carry a node's credentials from the launcher to the node process.
USER_ENV = "RDLMPC_ZENOH_USER"
PASSWORD_ENV = "RDLMPC_ZENOH_PASSWORD"
#: The path of the 0600 file with a process's credentials (JSON: node -> [user, password]), read and removed
#: by the process as it starts.
CREDENTIALS_ENV = "RDLMPC_ZENOH_CREDENTIALS"
#: What the launcher tells the recorder about the run's security (recorded as metadata).
MODE_ENV = "RDLMPC_SECURITY"
#: Security modes: the launcher's own router with per-run credentials and ACL; a router the user
#: brought (``--connect``; secured by its own config, e.g. ``rdlmpc deploy``); nothing.
MODES = ("acl", "external", "insecure")
#: The read-only user, for viewers.
MONITOR = "monitor"
#: The launcher's user, for a router of your own (the embedded router's launcher is the router).
LAUNCHER = "launcher"
#: Bytes of randomness per password (URL-safe base64: 32 characters).
PASSWORD_BYTES = 24


def _allow(
    rule_id: str,
    keys: list[str],
    messages: tuple[str, ...] = ("put", "liveliness_token"),
    flows: tuple[str, ...] = ("ingress",),
) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": list(messages), "key_exprs": keys}


def node_keys(run: str, n_agents: int, central: bool) -> dict[str, list[str]]:
    """The keys each node of the run ``run`` (an id, or ``*``) may put on and hold its token on: its own only."""
    p = f"{ROOT}/{run}/{VERSION_CHUNK}"
    lv = f"{LIVELINESS_ROOT}/{run}"
    keys = {
        "plant": [f"{p}/link/*/measurement", f"{p}/plant/**", f"{p}/node/plant/**", f"{lv}/plant"],
        "recorder": [f"{p}/node/recorder/**", f"{lv}/recorder"],
    }
    if central:
        keys["central"] = [f"{p}/link/*/control", f"{p}/central/**", f"{p}/node/central/**", f"{lv}/central"]
    else:
        for i in range(n_agents):
            name = agent_node(i)
            keys[name] = [
                *(f"{p}/link/{i}/{what}" for what in ("estimate", "plan", "control", "certificate", "heartbeat")),
                f"{p}/node/{name}/**",
                f"{lv}/{name}",
            ]
    return keys


def _reading(run: str) -> list[dict[str, Any]]:
    """The rules every authenticated user has: subscribe, query liveliness, be sent what others publish."""
    p, lv = f"{ROOT}/{run}/{VERSION_CHUNK}", f"{LIVELINESS_ROOT}/{run}"
    return [
        _allow(
            "subscribe",
            [f"{p}/**", f"{lv}/*"],
            ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"),
            ("ingress", "egress"),
        ),
        _allow("deliver", [f"{p}/**", f"{lv}/*"], ("put", "delete", "liveliness_token", "reply"), ("egress",)),
    ]


def access_control(
    run: str,
    n_agents: int,
    central: bool,
    hosts: tuple[str, ...] = (),
    routers: dict[str, tuple[str, ...]] | None = None,
) -> dict[str, Any]:
    """The ``access_control`` section for the run ``run`` (an id, or ``*`` for any run).

    Generated for any number of agents; each node's rule lists exactly its own keys. ``hosts``: the host
    daemons' users (``host-<name>``) and their keys (:func:`~rdlmpc.protocol.hosting.host_rules`). ``routers``:
    host name -> the nodes on that host, for the router of each host (user ``router-<name>``, :func:`router_user`),
    which may put on those nodes' keys only (the union of their rules) and is sent what the others publish.
    """
    p = f"{ROOT}/{run}/{VERSION_CHUNK}"
    own = node_keys(run, n_agents, central)
    rules = [
        *_reading(run),
        *(_allow(node, keys) for node, keys in own.items()),
        # the launcher's events (restarts, peers down); with the embedded router it is the router itself
        _allow("launcher", [f"{p}/node/launcher/**"], ("put",)),
    ]
    subjects = [{"id": node, "usernames": [node]} for node in (*own, LAUNCHER, MONITOR)]
    policies = [{"rules": [node], "subjects": [node]} for node in (*own, LAUNCHER)]
    for host, nodes in (routers or {}).items():
        user = router_user(host)
        unknown = [n for n in nodes if n not in own]
        if unknown:
            raise ValueError(f"router of host {host}: {', '.join(unknown)} is no node of this run")
        rules += [
            _allow(user, [k for n in nodes for k in own[n]]),
            # its readiness: it sees its host daemon's token, which only this router holds (the daemon's session)
            _allow(f"{user}-ready", [host_token(host)], ("declare_liveliness_subscriber",), ("ingress", "egress")),
            _allow(f"{user}-sees", [host_token(host)], ("liveliness_token",), ("egress",)),
        ]
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"rules": [user, f"{user}-ready", f"{user}-sees"], "subjects": [user]})
    host_rules_, host_subjects, host_policies = host_rules(hosts, LAUNCHER)
    rules += host_rules_
    policies += host_policies
    everyone = [s["id"] for s in subjects]  # a host daemon hears nothing of a run: only its orders
    subjects += host_subjects
    policies.insert(0, {"rules": ["subscribe", "deliver"], "subjects": everyone})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


#: The user of a host's own router, as it logs in to the run's (main) router: ``router-<host>``.
ROUTER_USER_PREFIX = "router-"
#: The subject of a host router's link to the main router: the one link it connects out on. The host's router
#: listens on a Unix socket only (in its daemon's private folder), so its only TCP or TLS link is that one.
UPSTREAM = "upstream"
#: Every message kind Zenoh's access control knows: the upstream link carries the whole run both ways.
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def router_user(host: str) -> str:
    """The main router's user for the router of the host ``host``: ``router-<host>``."""
    return ROUTER_USER_PREFIX + check_host_name(host)


def host_router_access_control(
    run: str, n_agents: int, central: bool, host: str, nodes: tuple[str, ...], scheme: str
) -> dict[str, Any]:
    """The ``access_control`` of a host's own router (``rdlmpc host`` with ``run --router-per-host``).

    Its clients are that host's ``nodes`` (on its Unix socket, by user name): each may put on its own keys only
    and subscribe to the run, as on the main router. Its one link out, to the main router over ``scheme``
    (``tcp`` or ``tls``, matched by Zenoh's ``link_protocols``), carries the run's keys both ways: the main router
    authenticated itself to nobody here, so that link is the subject by its protocol, which no client of this
    router has (they come over the socket); it also brings the host daemon's token (``host``'s, held on the main
    router), by which this router knows it is linked. Default deny: anything else (the hosts' orders, another
    run's keys) is dropped.
    """
    p, lv = f"{ROOT}/{run}/{VERSION_CHUNK}", f"{LIVELINESS_ROOT}/{run}"
    own = node_keys(run, n_agents, central)
    unknown = [n for n in nodes if n not in own]
    if unknown:
        raise ValueError(f"host router: {', '.join(unknown)} is no node of this run")
    rules = [
        *_reading(run),
        *(_allow(n, own[n]) for n in nodes),
        _allow(UPSTREAM, [f"{p}/**", f"{lv}/*", host_token(host)], ALL_MESSAGES, ("ingress", "egress")),
    ]
    subjects = [{"id": n, "usernames": [n]} for n in nodes] + [{"id": UPSTREAM, "link_protocols": [scheme]}]
    policies = [
        {"rules": ["subscribe", "deliver"], "subjects": list(nodes)},
        *({"rules": [n], "subjects": [n]} for n in nodes),
        {"rules": [UPSTREAM], "subjects": [UPSTREAM]},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class RunSecurity:
    """One run's users (node name -> password) and where the router's user file lives."""

    run: str
    n_agents: int
    central: bool
    passwords: dict[str, str] = field(repr=False)
    directory: Path

    @classmethod
    def generate(
        cls, run: str, n_agents: int, central: bool, directory: Path, hosts: tuple[str, ...] = ()
    ) -> "RunSecurity":
        names = (*node_names(n_agents, central), LAUNCHER, MONITOR, *map(host_user, hosts))
        return cls(
            run=run,
            n_agents=n_agents,
            central=central,
            directory=Path(directory),
            passwords={n: secrets.token_urlsafe(PASSWORD_BYTES) for n in names},
        )

    @property
    def users_file(self) -> Path:
        return self.directory / "zenoh-users.txt"

    def write(self) -> None:
        """The router's user file, ``user:password`` per line, readable by this user only, in the run's
        directory (made 0700)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        os.chmod(self.directory, 0o700)
        write_private(self.users_file, "".join(f"{u}:{p}\n" for u, p in self.passwords.items()))

    def credentials_file(self, nodes: tuple[str, ...]) -> Path:
        """The file that hands ``nodes`` (one process's) their credentials."""
        return self.directory / f".credentials-{nodes[0]}{f'+{len(nodes) - 1}' if len(nodes) > 1 else ''}.json"

    def prepare(self, nodes: tuple[str, ...]) -> Callable[[], None]:
        """What to call before each start of the process of ``nodes``: writes its credentials file (0600),
        which the process reads and removes as it starts."""
        path, text = self.credentials_file(nodes), json.dumps({n: list(self.credentials(n)) for n in nodes})

        def hand_over() -> None:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            write_private(path, text)

        return hand_over

    def remove(self) -> None:
        """The run's secrets off the disk once it is over: the router's user file and any credentials file a
        process did not take (it died before reading it)."""
        for f in (self.users_file, *self.directory.glob(".credentials-*.json")):
            f.unlink(missing_ok=True)

    def router_extra(self) -> dict[str, Any]:
        """Keys of the embedded router's config: authentication and the run's access-control list."""
        return {
            "transport/auth/usrpwd/dictionary_file": str(self.users_file),
            "access_control": access_control(self.run, self.n_agents, self.central),
        }

    def credentials(self, node: str) -> tuple[str, str]:
        return node, self.passwords[node]

    def env(self, node: str) -> dict[str, str]:
        """The environment that names ``node``'s credentials file (:meth:`prepare`; and tells the recorder the
        mode): no secret in it."""
        return self.host_env((node,))

    def host_env(self, nodes: tuple[str, ...]) -> dict[str, str]:
        """The environment of a process that hosts ``nodes`` (``--agents-per-process``): one file with each
        node's own credentials, none of the process's own: each node's session logs in as that node, so the
        access-control list binds each one's keys to it as before."""
        return {CREDENTIALS_ENV: str(self.credentials_file(nodes)), MODE_ENV: "acl"}


def process_env(
    security: RunSecurity | None, nodes: tuple[str, ...], base: dict[str, str], mode: str
) -> dict[str, Any]:
    """The launcher's ``ProcessSpec`` keys for the process of ``nodes``: its environment (``base`` and the
    security mode; with ``security``, the path of its credentials file) and what writes that file before each
    start (:meth:`RunSecurity.prepare`)."""
    if security is None:
        return {"env": {**base, MODE_ENV: mode}, "prepare": None}
    return {"env": {**base, **security.host_env(nodes)}, "prepare": security.prepare(nodes)}


def client_extra(user: str, password: str) -> dict[str, Any]:
    """Keys of a client config that log in as ``user``."""
    return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}


def hosted_env_names(node: str) -> tuple[str, str]:
    """The environment variables of ``node``'s user and password in a process hosting several nodes:
    ``RDLMPC_ZENOH_USER_AGENT_3``, ``RDLMPC_ZENOH_PASSWORD_AGENT_3``."""
    suffix = node.upper().replace("-", "_")
    return f"{USER_ENV}_{suffix}", f"{PASSWORD_ENV}_{suffix}"


#: The credentials files this process has read (and removed), by path: each of its nodes takes its own entry.
_TAKEN: dict[str, dict[str, tuple[str, str]]] = {}
#: A host's agents open their sessions on threads of their own, together: without it a second thread could
#: find the file already removed by the first and record it as empty, and its session would then try the
#: router without credentials until its connect timed out.
_TAKING = threading.Lock()


def _take(path: str) -> dict[str, tuple[str, str]]:
    """The credentials in ``path``, which is removed once read (empty: no such file, or not one of ours)."""
    with _TAKING:
        return _take_locked(path)


def _take_locked(path: str) -> dict[str, tuple[str, str]]:
    if path not in _TAKEN:
        try:
            with open(path, encoding="utf-8") as f:
                data = json.load(f)
            os.unlink(path)
        except (OSError, ValueError):
            data = {}
        _TAKEN[path] = (
            {n: (str(c[0]), str(c[1])) for n, c in data.items() if isinstance(c, list) and len(c) == 2}
            if isinstance(data, dict)
            else {}
        )
    return _TAKEN[path]


def credentials_from_env(env: dict[str, str] | None = None, node: str | None = None) -> tuple[str, str] | None:
    """The node's credentials, if the launcher gave it some: from the file :data:`CREDENTIALS_ENV` names (read
    and removed the first time), else from :data:`USER_ENV` and :data:`PASSWORD_ENV`; ``node``: those of one
    node hosted with others (:meth:`RunSecurity.host_env`)."""
    env = os.environ if env is None else env
    path = env.get(CREDENTIALS_ENV)
    if path:
        creds = _take(path)
        if node is not None:
            return creds.get(node)
        return next(iter(creds.values())) if len(creds) == 1 else None
    user_var, password_var = (USER_ENV, PASSWORD_ENV) if node is None else hosted_env_names(node)
    user, password = env.get(user_var), env.get(password_var)
    return (user, password) if user and password else None


def write_private(path: Path, text: str) -> None:
    """``text`` into ``path``, readable and writable by this user only, whatever was there before."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def mode_from_env() -> str:
    mode = os.environ.get(MODE_ENV, "external")
    return mode if mode in MODES else "external"


def deployment_files(directory: Path, n_agents: int, central: bool) -> list[Path]:
    """A router config (authentication, access control for ``rdlmpc/*/v1`` and ``@rdlmpc_lv/*``), its user file and one
    client config per node (each with its own user), for a router of your own: ``rdlmpc deploy``.

    Passwords are fresh; every file is written 0600. The user file's path in the router config is
    absolute, so the router can be started from anywhere.
    """
    directory = Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    sec = RunSecurity.generate("*", n_agents, central, directory)
    users = directory / "users.txt"
    written = []

    def put(path: Path, text: str) -> None:
        write_private(path, text)
        written.append(path)

    put(users, "".join(f"{u}:{p}\n" for u, p in sec.passwords.items()))
    router = {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
        "access_control": access_control("*", n_agents, central),
    }
    put(
        directory / "router.json5",
        "// rdlmpc router --zenoh-config router.json5 (generated by rdlmpc deploy)\n"
        + json.dumps(router, indent=1)
        + "\n",
    )
    for name, password in sec.passwords.items():
        node = {"transport": {"auth": {"usrpwd": {"user": name, "password": password}}}}
        put(
            directory / f"{name}.json5",
            f"// the {name} node: --zenoh-config {name}.json5\n" + json.dumps(node, indent=1) + "\n",
        )
    return written


__all__ = [
    "CREDENTIALS_ENV",
    "MODES",
    "MONITOR",
    "PASSWORD_ENV",
    "RunSecurity",
    "USER_ENV",
    "access_control",
    "host_router_access_control",
    "node_keys",
    "router_user",
    "client_extra",
    "credentials_from_env",
    "deployment_files",
    "process_env",
    "write_private",
    "hosted_env_names",
    "mode_from_env",
]
