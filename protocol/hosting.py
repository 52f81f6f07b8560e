"""What a launcher and the host daemons of a run say to each other (``rdlmpc host``, ``rdlmpc run --hosts``):
the keys, the messages, and the access-control rules that make each host's keys its own.

A host daemon is started before any run, so its keys name the host, not a run:

* ``@rdlmpc_host/<name>``: its liveliness token (it is up and listening for orders);
* ``rdlmpc_host/<name>/order``: the launcher's orders to it (:class:`Prepare`, :class:`Start`, :class:`Stop`);
  only the launcher may put there and only that host may receive them: a :class:`Prepare` carries the
  Zenoh configs (credentials, certificates) of that host's agents;
* ``@rdlmpc_host/<name>/launcher``: the launcher's token for that host while a run lasts (the host ends the run's
  processes when it goes);
* ``rdlmpc_host/<name>/report``: what the host says back (:class:`Prepared`, :class:`Exited`, :class:`Log`,
  :class:`Stopped`, :class:`Refused`), which only the launcher may receive.

Messages are JSON, decoded into typed Structs (msgspec: unknown fields and wrong types refused, one line).
Pure: no Zenoh here.
"""

from __future__ import annotations

import re
from typing import Any, Union

import msgspec

#: The root of the hosts' keys and of their liveliness tokens (outside every run's ``rdlmpc/<run>/v1``).
HOSTS_ROOT = "rdlmpc_host"
HOSTS_LIVELINESS = "@rdlmpc_host"
#: A host's name: it becomes a key chunk, a user name (``host-<name>``) and a folder.
HOST_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,62}")
#: The user name of a host daemon's session.
HOST_USER_PREFIX = "host-"


def check_host_name(name: str) -> str:
    if not HOST_NAME.fullmatch(name):
        raise ValueError(
            f"host name {name!r}: expected letters, digits, '.', '_', '-' (at most 63), starting with a letter or digit"
        )
    return name


def host_user(name: str) -> str:
    """The router user of the host daemon ``name``: ``host-<name>``."""
    return HOST_USER_PREFIX + check_host_name(name)


def order_key(name: str) -> str:
    return f"{HOSTS_ROOT}/{check_host_name(name)}/order"


def report_key(name: str) -> str:
    return f"{HOSTS_ROOT}/{check_host_name(name)}/report"


def host_token(name: str) -> str:
    return f"{HOSTS_LIVELINESS}/{check_host_name(name)}"


def launcher_token(name: str) -> str:
    """The launcher's token for the host ``name``, held while a run with it lasts: a host whose launcher is gone
    ends that run's processes (they would wait for a plant that is gone too)."""
    return f"{HOSTS_LIVELINESS}/{check_host_name(name)}/launcher"


#: Every host's token (the launcher's liveliness subscription).
ALL_HOSTS = f"{HOSTS_LIVELINESS}/*"


class Prepare(msgspec.Struct, tag="prepare", forbid_unknown_fields=True):
    """A run for this host: its id, its config (``RunConfig.to_dict()``) and each of its agents' Zenoh config
    (JSON5 text, with that agent's own credentials and certificate); the agents reach the router as the host
    does (its own ``--connect``: the launcher's address of the router may be loopback).
    ``realtime``: measure whether this host keeps the period with its agents (admission). ``router`` and
    ``router_users`` (``rdlmpc run --router-per-host``): this host's own router's config and its clients' users
    (``rdlmpc deploy``'s ``router-<host>.json5`` and ``router-<host>.users.txt``); the host then opens that router
    for the run and its agents connect to it instead."""

    run: str
    config: dict[str, Any]
    zenoh: dict[str, str]
    realtime: bool = False
    router: str = ""
    router_users: str = ""


class Start(msgspec.Struct, tag="start", forbid_unknown_fields=True):
    """Start (or, if it runs, restart) one process of the prepared run: ``argv`` is the node command after
    ``rdlmpc`` without the run's own options (``["agent", "--link", "4"]``); ``nodes`` the agents it runs
    (their Zenoh configs); ``restarts``: the launcher's count, which the process is told."""

    run: str
    name: str
    argv: list[str]
    nodes: list[str]
    env: dict[str, str]
    restarts: int = 0


class Stop(msgspec.Struct, tag="stop", forbid_unknown_fields=True):
    """Stop every process of ``run`` (SIGINT, SIGTERM, SIGKILL) and forget it (its files removed)."""

    run: str


Order = Union[Prepare, Start, Stop]


class Prepared(msgspec.Struct, tag="prepared", forbid_unknown_fields=True):
    """The host holds the run (config written, problems compiled); ``admission``: its real-time verdict line
    (empty when not asked), ``fits``: whether it keeps the period; ``cores``: the cores it has."""

    run: str
    cores: int
    admission: str = ""
    fits: bool = True


class Exited(msgspec.Struct, tag="exited", forbid_unknown_fields=True):
    """A process of the run ended by itself: its exit code (negative: killed by that signal)."""

    run: str
    name: str
    returncode: int


class Log(msgspec.Struct, tag="log", forbid_unknown_fields=True):
    """New output of a process (its stdout and stderr as its log file holds them)."""

    run: str
    name: str
    text: str


class Stopped(msgspec.Struct, tag="stopped", forbid_unknown_fields=True):
    """Every process of the run stopped: per process ``[returncode, signal needed or ""]``."""

    run: str
    codes: dict[str, tuple[int, str]]


class Refused(msgspec.Struct, tag="refused", forbid_unknown_fields=True):
    """An order the host could not carry out, and why (one line)."""

    run: str
    reason: str


Report = Union[Prepared, Exited, Log, Stopped, Refused]

_ORDERS = msgspec.json.Decoder(Order)
_REPORTS = msgspec.json.Decoder(Report)


def encode(message: msgspec.Struct) -> bytes:
    return msgspec.json.encode(message)


def decode_order(data: bytes) -> Order:
    """An order, or ``ValueError`` with one line saying what is wrong."""
    try:
        return _ORDERS.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise ValueError(f"bad order: {exc}") from None


def decode_report(data: bytes) -> Report:
    try:
        return _REPORTS.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise ValueError(f"bad report: {exc}") from None


def host_rules(hosts: tuple[str, ...], launcher: str) -> tuple[list[dict], list[dict], list[dict]]:
    """Access-control rules, subjects and policies for the host daemons ``hosts`` and the ``launcher`` user
    (merged into :func:`~rdlmpc.protocol.security.access_control`): each host may put its reports, hold its
    token and subscribe to its own orders, which the router sends to it alone; the launcher may put orders and
    subscribe to the reports and tokens, which the router sends to it alone."""

    def rule(rule_id: str, keys: list[str], messages: list[str], flows: list[str]) -> dict[str, Any]:
        return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}

    declare = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
    rules, subjects, policies = [], [], []
    for h in hosts:
        user = host_user(h)
        mine = [order_key(h), report_key(h), host_token(h), launcher_token(h)]
        rules += [
            rule(f"{user}-declares", mine, declare, ["ingress", "egress"]),
            rule(f"{user}-says", [report_key(h), host_token(h)], ["put", "liveliness_token"], ["ingress"]),
            rule(
                f"{user}-hears",
                [order_key(h), launcher_token(h)],
                ["put", "delete", "liveliness_token", "reply"],
                ["egress"],
            ),
        ]
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"rules": [f"{user}-declares", f"{user}-says", f"{user}-hears"], "subjects": [user]})
    if hosts:
        every = [f"{HOSTS_ROOT}/*/order", f"{HOSTS_ROOT}/*/report", ALL_HOSTS, f"{HOSTS_LIVELINESS}/*/launcher"]
        rules += [
            rule("launcher-declares", every, declare, ["ingress", "egress"]),
            rule(
                "launcher-orders",
                [f"{HOSTS_ROOT}/*/order", f"{HOSTS_LIVELINESS}/*/launcher"],
                ["put", "liveliness_token"],
                ["ingress"],
            ),
            rule(
                "launcher-hears",
                [f"{HOSTS_ROOT}/*/report", ALL_HOSTS],
                ["put", "delete", "liveliness_token", "reply"],
                ["egress"],
            ),
        ]
        policies.append({"rules": ["launcher-declares", "launcher-orders", "launcher-hears"], "subjects": [launcher]})
    return rules, subjects, policies


__all__ = [
    "ALL_HOSTS",
    "Exited",
    "HOST_NAME",
    "Log",
    "Order",
    "Prepare",
    "Prepared",
    "Refused",
    "Report",
    "Start",
    "Stop",
    "Stopped",
    "check_host_name",
    "decode_order",
    "decode_report",
    "encode",
    "host_rules",
    "host_token",
    "host_user",
    "launcher_token",
    "order_key",
    "report_key",
]
