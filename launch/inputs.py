"""The command line's inputs, each checked before anything starts: a bad one is a one-line
:class:`~rdlmpc.plant.system.ConfigError` naming the option and what is wrong with it.

Files to read, directories to write, Zenoh configs and endpoints (parsed by Zenoh itself, nothing
opened), recordings (the MCAP magic), the live view's port, and the run's config from ``--config`` /
``--preset`` and the options that override it.
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import tempfile
from pathlib import Path

from ..plant.validate import ConfigError
from ..protocol.config import RunConfig, load, preset
from ..protocol.mcapread import MAGIC

#: Exit codes: a wrong command line, config or input file; a run (or router) that failed.
EXIT_USAGE = 2
EXIT_FAILED = 1


class RunFailed(RuntimeError):
    """The input was right but the run (or the router) failed: exit code :data:`EXIT_FAILED`."""


#: The exit code of ``rdlmpc run --hosts`` when a host did not show up within ``--hosts-timeout`` (nothing started).
EXIT_HOSTS_MISSING = 3
#: How long ``rdlmpc run --hosts`` waits for every host's daemon to show up by default [s] (``--hosts-timeout``).
HOSTS_TIMEOUT = 60.0


class HostsMissing(RunFailed):
    """Hosts of a run that did not show up in time (:data:`EXIT_HOSTS_MISSING`); the message names them."""


def one_line(text: str) -> str:
    """An error message as one line, without the Rust source locations Zenoh appends (`` at /...rs:12.``)."""
    m = re.search(r'msg: "(.*?)(?<!\\)"', text)  # zenoh's Json5Err(Message { msg: "..." }) wrapper
    if m:
        text = m.group(1)
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)
    return "; ".join(part.strip() for part in text.splitlines() if part.strip()) or "(no message)"


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run's config: ``--config`` or ``--preset`` (not both), then ``--method``, ``--duration``, ``--mode``,
    ``--seed``, ``--Ts`` and ``--agents`` over it."""
    if getattr(args, "config", None) and getattr(args, "preset", None):
        raise ConfigError(
            "--config and --preset: give one of them (a config file is complete on its own; "
            "start one from a preset with `rdlmpc config show --preset P --toml`)"
        )
    cfg = load(args.config) if getattr(args, "config", None) else preset(getattr(args, "preset", None) or "paper")
    run: dict = {}
    for name, key in (("method", "method"), ("duration", "duration"), ("mode", "mode"), ("seed", "seed"), ("Ts", "Ts")):
        v = getattr(args, name, None)
        if v is not None:
            run[key] = v
    if getattr(args, "agents", None) is not None:
        cfg = cfg.with_agents(args.agents)
    return cfg.replace(run=run) if run else cfg


def input_file(path: str, flag: str) -> Path:
    """``path`` as a readable file, or a one-line ConfigError naming ``flag``."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{flag}: no such file: {path}")
    if p.is_dir():
        raise ConfigError(f"{flag}: {path} is a directory, not a file")
    if not os.access(p, os.R_OK):
        raise ConfigError(f"{flag}: cannot read {path}: permission denied")
    return p


def output_dir(path: str, flag: str) -> Path:
    """``path`` as a directory to write into (made if missing), or a one-line ConfigError."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag}: {path} exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot make the directory {path}: {exc.strerror or exc}") from None
    try:  # a file made and removed, so the reason is the system's (a read-only file system, permissions)
        tempfile.TemporaryFile(dir=p).close()
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot write in {path}: {exc.strerror or exc}") from None
    return p


def zenoh_config_file(path: str | None) -> None:
    """A ``--zenoh-config`` (else ``$ZENOH_CONFIG``, Zenoh's own convention) that exists and that
    Zenoh parses, checked before anything opens."""
    from ..protocol.zenohcfg import ZENOH_CONFIG_ENV

    flag = "--zenoh-config"
    if path is None:
        path, flag = os.environ.get(ZENOH_CONFIG_ENV) or None, ZENOH_CONFIG_ENV
    if path is None:
        return
    input_file(path, flag)
    import zenoh

    try:
        zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh.ZError: JSON5 syntax, unknown keys
        text = str(exc)
        # A JSON5 syntax error comes as a multi-line pest report: keep its position and its verdict.
        where, what = re.search(r"--> (\d+):(\d+)", text), re.search(r"^\s*= (.+)$", text, re.M)
        if where and what:
            text = f"not valid JSON5 at line {where[1]}, column {where[2]}: {what[1]}"
        raise ConfigError(f"{flag}: {path}: {one_line(text)}") from None


def endpoints(eps: list[str] | None, flag: str) -> None:
    """Endpoints of the form ``<protocol>/<address>``, checked by Zenoh's own parser (no connection made)."""
    if not eps:
        return
    from ..protocol.zenohcfg import client_config

    for ep in eps:
        try:
            client_config([ep])
        except Exception as exc:  # zenoh.ZError
            raise ConfigError(f"{flag}: {ep!r}: {one_line(str(exc))}") from None


def recording(path: str, cmd: str = "replay") -> Path:
    """A file that is (the start of) an MCAP recording, or a one-line ConfigError saying what it is."""
    p = input_file(path, cmd)
    if p.stat().st_size == 0:
        raise ConfigError(f"{cmd}: {path} is empty (0 bytes), not an MCAP recording")
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
    # A prefix of the magic is a recorder killed before its header: read_run reports it as truncated.
    if not MAGIC.startswith(head) and head != MAGIC:
        raise ConfigError(f"{cmd}: {path} is not an MCAP file (it does not start with the MCAP magic bytes)")
    return p


def node_config(path: str) -> RunConfig:
    """A node's ``--config``: the launcher's ``config.json``, or a TOML file."""
    if path.endswith(".json"):
        import json

        from ..protocol.config import from_dict

        input_file(path, "--config")
        try:
            with open(path) as f:
                data = json.load(f)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--config: {path} is not valid JSON: {exc}") from None
        return from_dict(data)
    return load(path)


def live_port_free(host: str, port: int) -> None:
    """``host:port`` can be listened on now, or a one-line ConfigError (checked before anything starts)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--live-host: cannot resolve {host!r}: {exc.strerror or exc}") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will: TIME_WAIT is not "in use"
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(
                    f"--live: {host}:{port} is already in use; choose another port (--live PORT)"
                ) from None
            raise ConfigError(f"--live: cannot listen on {host}:{port}: {exc.strerror or exc}") from None


def live_available() -> None:
    """foxglove-sdk is installed (found, not imported: the launcher itself never imports it)."""
    from importlib.util import find_spec

    if find_spec("foxglove") is None:
        raise ConfigError("--live: needs foxglove-sdk, which is not installed (pip install 'rdlmpc[live]')")
