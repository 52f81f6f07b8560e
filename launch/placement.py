"""Where a run's agents go (``rdlmpc run --hosts hosts.toml`` or ``--host NAME=LINKS``): the hosts file, checked,
and each host's agent processes, decided up front and pure (no process started, nothing opened).

``hosts.toml``::

    [host.b]                 # the machine whose `rdlmpc host --name b` runs these links' agents
    links = [4, 5, 6, 7]
    agents_per_process = 1   # optional: K of its agents to a process (default: the run's --agents-per-process)

Every link no host names runs on the launcher's machine, with the plant and the recorder. Unknown keys, a link
out of range or on two hosts, a bad name: one line naming the file and what is wrong.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..plant.validate import ConfigError, check_keys, integer
from ..protocol.config import RunConfig
from ..protocol.hosting import check_host_name
from ..protocol.keys import agent_node
from ..protocol.security import MODE_ENV
from .plan import AGENT_RESTARTS, groups_of, host_name
from .supervisor import ProcessSpec

#: The keys of a ``[host.NAME]`` table.
HOST_KEYS = ("links", "agents_per_process")


@dataclass(frozen=True)
class HostSpec:
    """One host of a run: the links whose agents it runs, ``per_process`` of them to a process (None: the run's)."""

    links: tuple[int, ...]
    per_process: int | None = None


@dataclass(frozen=True)
class RemoteProcess:
    """A process the launcher has a host start: its host, its spec (``argv``: the node command after ``rdlmpc``,
    without the run's own options, which the host adds) and the agents it runs."""

    host: str
    spec: ProcessSpec
    nodes: tuple[str, ...]


def _links(value: object, where: str) -> tuple[int, ...]:
    if (
        not isinstance(value, list)
        or not value
        or not all(isinstance(i, int) and not isinstance(i, bool) for i in value)
    ):
        raise ConfigError(f"{where}: links: expected a non-empty list of link numbers, got {value!r}")
    return tuple(value)


def read_hosts_file(path: Path) -> dict[str, HostSpec]:
    """``hosts.toml`` (module notes) -> host name -> :class:`HostSpec`; a one-line ConfigError if it is wrong."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"--hosts: cannot read {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--hosts: {path} is not valid TOML: {exc}") from None
    extra = sorted(set(data) - {"host"})
    if extra:
        raise ConfigError(f"--hosts: {path}: unknown key(s) {', '.join(extra)} (expected [host.NAME] tables)")
    tables = data.get("host")
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"--hosts: {path} names no host (expected [host.NAME] tables with links = [...])")
    hosts: dict[str, HostSpec] = {}
    for name, table in tables.items():
        where = f"--hosts: {path}: host.{name}"
        try:
            check_host_name(name)
        except ValueError as exc:
            raise ConfigError(f"--hosts: {path}: {exc}") from None
        check_keys(where, table, HOST_KEYS, required=("links",))
        k = table.get("agents_per_process")
        if k is not None:
            integer(f"{where}.agents_per_process", k, minimum=1)
        hosts[name] = HostSpec(_links(table["links"], where), k)
    return hosts


def parse_host_options(specs: list[str]) -> dict[str, HostSpec]:
    """``--host NAME=LINKS`` (repeatable): ``b=4,5,6,7`` or ``b=4-7`` -> host name -> :class:`HostSpec`."""
    hosts: dict[str, HostSpec] = {}
    for spec in specs:
        name, sep, listed = spec.partition("=")
        links: list[int] = []
        try:
            check_host_name(name)
            for part in listed.split(","):
                lo, dash, hi = part.partition("-")
                links += list(range(int(lo), int(hi) + 1)) if dash else [int(lo)]
        except ValueError:
            raise ConfigError(f"--host: expected NAME=LINKS (e.g. b=4,5,6,7 or b=4-7), got {spec!r}") from None
        if not sep or not links:
            raise ConfigError(f"--host: expected NAME=LINKS (e.g. b=4,5,6,7 or b=4-7), got {spec!r}")
        if name in hosts:
            raise ConfigError(f"--host: {name} is given twice")
        hosts[name] = HostSpec(tuple(links))
    return hosts


def check_placement(cfg: RunConfig, hosts: dict[str, HostSpec]) -> tuple[int, ...]:
    """Each host's links are links of ``cfg``, none on two hosts, and the method is a distributed one; the links
    left to the launcher's machine (a one-line ConfigError otherwise)."""
    if cfg.run.method.centralized:
        raise ConfigError(
            f"--hosts: {cfg.run.method} has one controller, on the launcher's machine: nothing to place on hosts"
        )
    owner: dict[int, str] = {}
    for name, spec in hosts.items():
        for i in spec.links:
            if not 0 <= i < cfg.n_agents:
                raise ConfigError(f"--hosts: host {name}: link {i} is not a link of this run (0..{cfg.n_agents - 1})")
            if i in owner:
                raise ConfigError(f"--hosts: link {i} is on both {owner[i]} and {name}")
            owner[i] = name
    return tuple(i for i in range(cfg.n_agents) if i not in owner)


def remote_processes(
    hosts: dict[str, HostSpec], per_process: int, env: dict[str, str], mode: str, restart: bool = True
) -> list[RemoteProcess]:
    """Each host's agent processes (one agent each, or K to a process as ``--agents-per-process``), with the
    launcher's environment ``env`` (no secret in it) and the security ``mode``; restarted as agents are."""
    procs = []
    for host, spec in hosts.items():
        for links in groups_of(sorted(spec.links), spec.per_process or per_process):
            nodes = tuple(map(agent_node, links))
            if len(links) == 1:
                name, argv = nodes[0], ["agent", "--link", str(links[0])]
            else:
                name, argv = host_name(links), ["agents", "--links", *map(str, links)]
            procs.append(
                RemoteProcess(
                    host,
                    ProcessSpec(name, argv, env={**env, MODE_ENV: mode}, restart=restart, max_restarts=AGENT_RESTARTS),
                    nodes,
                )
            )
    return procs


__all__ = ["HostSpec", "RemoteProcess", "check_placement", "parse_host_options", "read_hosts_file", "remote_processes"]
