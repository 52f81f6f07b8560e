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

The credentials reach each node process in its environment (:data:`USER_ENV`,
:data:`PASSWORD_ENV`; readable by the same user only, like a 0600 file) and the router's
user file is written 0600 in the run's own directory. ``--insecure`` turns all of this off;
the launcher and the recording then say so.

The same list, for any system, is what ``rdlmpc deploy`` writes for a router of your own
(``--connect``): :func:`deployment_files`.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .keys import LIVELINESS_ROOT, ROOT, VERSION_CHUNK, agent_node
from .nodes import node_names

#: Environment variables that carry a node's credentials from the launcher to the node process.
USER_ENV = "RDLMPC_ZENOH_USER"
PASSWORD_ENV = "RDLMPC_ZENOH_PASSWORD"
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


def _allow(rule_id: str, keys: list[str], messages: tuple[str, ...] = ("put", "liveliness_token"),
           flows: tuple[str, ...] = ("ingress",)) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": keys}


def access_control(run: str, n_agents: int, central: bool) -> dict[str, Any]:
    """The ``access_control`` section for the run ``run`` (an id, or ``*`` for any run).

    Generated for any number of agents; each node's rule lists exactly its own keys.
    """
    p = f"{ROOT}/{run}/{VERSION_CHUNK}"
    lv = f"{LIVELINESS_ROOT}/{run}"
    rules = [
        _allow("subscribe", [f"{p}/**", f"{lv}/*"],
               ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"), ("ingress", "egress")),
        _allow("deliver", [f"{p}/**", f"{lv}/*"], ("put", "delete", "liveliness_token", "reply"), ("egress",)),
        _allow("plant", [f"{p}/link/*/measurement", f"{p}/plant/**", f"{p}/node/plant/**", f"{lv}/plant"]),
        _allow("recorder", [f"{p}/node/recorder/**", f"{lv}/recorder"]),
        # the launcher's events (restarts, peers down); with the embedded router it is the router itself
        _allow("launcher", [f"{p}/node/launcher/**"], ("put",)),
    ]
    subjects = [{"id": "plant", "usernames": ["plant"]}, {"id": "recorder", "usernames": ["recorder"]},
                {"id": LAUNCHER, "usernames": [LAUNCHER]}, {"id": MONITOR, "usernames": [MONITOR]}]
    policies = [{"rules": ["plant"], "subjects": ["plant"]}, {"rules": ["recorder"], "subjects": ["recorder"]},
                {"rules": ["launcher"], "subjects": [LAUNCHER]}]
    if central:
        rules.append(_allow("central", [f"{p}/link/*/control", f"{p}/central/**", f"{p}/node/central/**",
                                        f"{lv}/central"]))
        subjects.append({"id": "central", "usernames": ["central"]})
        policies.append({"rules": ["central"], "subjects": ["central"]})
    else:
        for i in range(n_agents):
            name = agent_node(i)
            rules.append(_allow(name, [f"{p}/link/{i}/estimate", f"{p}/link/{i}/plan", f"{p}/link/{i}/control",
                                       f"{p}/link/{i}/certificate",
                                       f"{p}/link/{i}/heartbeat", f"{p}/node/{name}/**", f"{lv}/{name}"]))
            subjects.append({"id": name, "usernames": [name]})
            policies.append({"rules": [name], "subjects": [name]})
    everyone = [s["id"] for s in subjects]
    policies.insert(0, {"rules": ["subscribe", "deliver"], "subjects": everyone})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True)
class RunSecurity:
    """One run's users (node name -> password) and where the router's user file lives."""

    run: str
    n_agents: int
    central: bool
    passwords: dict[str, str] = field(repr=False)
    directory: Path

    @classmethod
    def generate(cls, run: str, n_agents: int, central: bool, directory: Path) -> "RunSecurity":
        names = (*node_names(n_agents, central), LAUNCHER, MONITOR)
        return cls(run=run, n_agents=n_agents, central=central, directory=Path(directory),
                   passwords={n: secrets.token_urlsafe(PASSWORD_BYTES) for n in names})

    @property
    def users_file(self) -> Path:
        return self.directory / "zenoh-users.txt"

    def write(self) -> None:
        """The router's user file, ``user:password`` per line, readable by this user only."""
        self.directory.mkdir(parents=True, exist_ok=True)
        text = "".join(f"{u}:{p}\n" for u, p in self.passwords.items())
        fd = os.open(self.users_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)

    def router_extra(self) -> dict[str, Any]:
        """Keys of the embedded router's config: authentication and the run's access-control list."""
        return {"transport/auth/usrpwd/dictionary_file": str(self.users_file),
                "access_control": access_control(self.run, self.n_agents, self.central)}

    def credentials(self, node: str) -> tuple[str, str]:
        return node, self.passwords[node]

    def env(self, node: str) -> dict[str, str]:
        """The environment that gives ``node``'s process its credentials (and the recorder the mode)."""
        user, password = self.credentials(node)
        return {USER_ENV: user, PASSWORD_ENV: password, MODE_ENV: "acl"}

    def host_env(self, nodes: tuple[str, ...]) -> dict[str, str]:
        """The environment of a process that hosts ``nodes`` (``--agents-per-process``): each node's own
        credentials under its own names (:func:`hosted_env_names`), none of its own: each node's session
        logs in as that node, so the access-control list binds each one's keys to it as before."""
        env = {MODE_ENV: "acl"}
        for node in nodes:
            user_var, password_var = hosted_env_names(node)
            env[user_var], env[password_var] = self.credentials(node)
        return env


def client_extra(user: str, password: str) -> dict[str, Any]:
    """Keys of a client config that log in as ``user``."""
    return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}


def hosted_env_names(node: str) -> tuple[str, str]:
    """The environment variables of ``node``'s user and password in a process hosting several nodes:
    ``RDLMPC_ZENOH_USER_AGENT_3``, ``RDLMPC_ZENOH_PASSWORD_AGENT_3``."""
    suffix = node.upper().replace("-", "_")
    return f"{USER_ENV}_{suffix}", f"{PASSWORD_ENV}_{suffix}"


def credentials_from_env(env: dict[str, str] | None = None, node: str | None = None) -> tuple[str, str] | None:
    """The node's credentials, if the launcher gave it some; ``node``: those of one node hosted with others
    (:meth:`RunSecurity.host_env`)."""
    env = os.environ if env is None else env
    user_var, password_var = (USER_ENV, PASSWORD_ENV) if node is None else hosted_env_names(node)
    user, password = env.get(user_var), env.get(password_var)
    return (user, password) if user and password else None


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
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        written.append(path)

    put(users, "".join(f"{u}:{p}\n" for u, p in sec.passwords.items()))
    router = {"transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
              "access_control": access_control("*", n_agents, central)}
    put(directory / "router.json5", "// rdlmpc router --zenoh-config router.json5 (generated by rdlmpc deploy)\n"
        + json.dumps(router, indent=1) + "\n")
    for name, password in sec.passwords.items():
        node = {"transport": {"auth": {"usrpwd": {"user": name, "password": password}}}}
        put(directory / f"{name}.json5", f"// the {name} node: --zenoh-config {name}.json5\n"
            + json.dumps(node, indent=1) + "\n")
    return written


__all__ = ["MODES", "MONITOR", "PASSWORD_ENV", "RunSecurity", "USER_ENV", "access_control", "client_extra",
           "credentials_from_env", "deployment_files", "hosted_env_names", "mode_from_env", "node_names"]
