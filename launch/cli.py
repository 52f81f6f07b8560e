"""The ``rdlmpc`` command: ``run`` (the main job), each node alone, ``replay``, ``simulate`` and ``config``.

Bad input never ends in a traceback: every path and option is checked before any node starts,
and each error is one line on stderr naming what is wrong, with exit code :data:`EXIT_USAGE`
(2: the command line, a config or an input file is wrong) or :data:`EXIT_FAILED` (1: the run
itself failed, e.g. a router could not be reached). A run that completed but failed its control
(``run``, ``simulate``, ``replay``, ``compare``) ends with a line naming the failures and exits 4
(an applied input not certified), 5 (the true state outside the certified set beyond its
confidence) or 6 (the loop diverged), the largest when several (launch/outcome.py). ``--preset`` and ``--config`` are refused
together: a config file is complete on its own (every key it leaves out takes the default, which
is the ``paper`` preset), so layering it over another preset would make one file mean different
runs; ``rdlmpc config show --preset P --toml`` prints a preset as a file to start from.
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import sys
from pathlib import Path

from ..plant.system import ConfigError
from ..agents.methods import Method
from ..protocol.config import METHODS, MODES, PRESETS, RunConfig, load, preset
from .views import add_parser as add_views_parser, command as views_command
from .stress import COMPARE_METHODS, add_options as add_stress_options, command as stress_command

#: Exit codes: a wrong command line, config or input file; a run (or router) that failed.
EXIT_USAGE = 2
EXIT_FAILED = 1
#: Set to anything to get the traceback of an unexpected error instead of its one line.
DEBUG_ENV = "RDLMPC_DEBUG"


class RunFailed(RuntimeError):
    """The input was right but the run (or the router) failed: exit code 1."""


def _one_line(text: str) -> str:
    """An error message as one line, without the Rust source locations Zenoh appends (`` at /...rs:12.``)."""
    m = re.search(r'msg: "(.*?)(?<!\\)"', text)  # zenoh's Json5Err(Message { msg: "..." }) wrapper
    if m:
        text = m.group(1)
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)
    return "; ".join(part.strip() for part in text.splitlines() if part.strip()) or "(no message)"


def _config(args: argparse.Namespace) -> RunConfig:
    if getattr(args, "config", None) and getattr(args, "preset", None):
        raise ConfigError("--config and --preset: give one of them (a config file is complete on its own; "
                          "start one from a preset with `rdlmpc config show --preset P --toml`)")
    cfg = load(args.config) if getattr(args, "config", None) else preset(getattr(args, "preset", None) or "paper")
    run: dict = {}
    for name, key in (("method", "method"), ("duration", "duration"), ("mode", "mode"), ("seed", "seed"),
                      ("Ts", "Ts")):
        v = getattr(args, name, None)
        if v is not None:
            run[key] = v
    if getattr(args, "agents", None) is not None:
        cfg = cfg.with_agents(args.agents)
    return cfg.replace(run=run) if run else cfg


def _input_file(path: str, flag: str) -> Path:
    """``path`` as a readable file, or a one-line ConfigError naming ``flag``."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{flag}: no such file: {path}")
    if p.is_dir():
        raise ConfigError(f"{flag}: {path} is a directory, not a file")
    if not os.access(p, os.R_OK):
        raise ConfigError(f"{flag}: cannot read {path}: permission denied")
    return p


def _output_dir(path: str, flag: str) -> Path:
    """``path`` as a directory to write into (made if missing), or a one-line ConfigError."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag}: {path} exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot make the directory {path}: {exc.strerror or exc}") from None
    if not os.access(p, os.W_OK):
        raise ConfigError(f"{flag}: cannot write in {path}: permission denied")
    return p


def _zenoh_config(path: str | None) -> None:
    """A ``--zenoh-config`` (else ``$ZENOH_CONFIG``, Zenoh's own convention) that exists and that
    Zenoh parses, checked before anything opens."""
    from ..protocol.zenohcfg import ZENOH_CONFIG_ENV

    flag = "--zenoh-config"
    if path is None:
        path, flag = os.environ.get(ZENOH_CONFIG_ENV) or None, ZENOH_CONFIG_ENV
    if path is None:
        return
    _input_file(path, flag)
    import zenoh

    try:
        zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh.ZError: JSON5 syntax, unknown keys
        text = str(exc)
        # A JSON5 syntax error comes as a multi-line pest report: keep its position and its verdict.
        where, what = re.search(r"--> (\d+):(\d+)", text), re.search(r"^\s*= (.+)$", text, re.M)
        if where and what:
            text = f"not valid JSON5 at line {where[1]}, column {where[2]}: {what[1]}"
        raise ConfigError(f"{flag}: {path}: {_one_line(text)}") from None


def _endpoints(endpoints: list[str] | None, flag: str) -> None:
    """Endpoints of the form ``<protocol>/<address>``, checked by Zenoh's own parser (no connection made)."""
    if not endpoints:
        return
    from ..protocol.zenohcfg import client_config

    for ep in endpoints:
        try:
            client_config([ep])
        except Exception as exc:  # zenoh.ZError
            raise ConfigError(f"{flag}: {ep!r}: {_one_line(str(exc))}") from None


_MCAP_MAGIC = b"\x89MCAP0\r\n"  #: the first bytes of every MCAP file (``mcap`` spec: magic)


def _recording(path: str, cmd: str = "replay") -> Path:
    """A file that is (the start of) an MCAP recording, or a one-line ConfigError saying what it is."""
    p = _input_file(path, cmd)
    if p.stat().st_size == 0:
        raise ConfigError(f"{cmd}: {path} is empty (0 bytes), not an MCAP recording")
    with open(p, "rb") as f:
        head = f.read(len(_MCAP_MAGIC))
    # A prefix of the magic is a recorder killed before its header: read_run reports it as truncated.
    if not _MCAP_MAGIC.startswith(head) and head != _MCAP_MAGIC:
        raise ConfigError(f"{cmd}: {path} is not an MCAP file (it does not start with the MCAP magic bytes)")
    return p


#: ``prctl`` option: the signal this process gets when its parent dies (Linux).
_PR_SET_PDEATHSIG = 1


def _die_with_launcher() -> None:
    """A node the launcher started ends with it, even when the launcher is SIGKILLed.

    The kernel sends SIGTERM when the parent dies (``PR_SET_PDEATHSIG``; the recorder then
    finishes its file, the others just end); if the launcher is already gone, exit at once.
    Nodes started by hand (no launcher in their environment) are left alone.
    """
    import os
    import signal

    from .supervisor import SUPERVISOR_PID_ENV

    parent = os.environ.get(SUPERVISOR_PID_ENV)
    if not parent or not parent.isdigit():
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: the node still exits when its heartbeat finds no launcher-run router
    if os.getppid() != int(parent):
        print("rdlmpc: error: the launcher that started this node is gone", file=sys.stderr)
        raise SystemExit(1)


def _load_any(path: str) -> RunConfig:
    if path.endswith(".json"):
        import json

        from ..protocol.config import from_dict

        _input_file(path, "--config")
        try:
            with open(path) as f:
                data = json.load(f)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--config: {path} is not valid JSON: {exc}") from None
        return from_dict(data)
    return load(path)


def _node_common(p: argparse.ArgumentParser, hosts: bool = False) -> None:
    p.add_argument("--config", required=True, help="the run's config (TOML, or the launcher's config.json)")
    p.add_argument("--run", required=True, help="run id (the Zenoh namespace)")
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", nargs="+" if hosts else None, help="Zenoh JSON5 config file(s) to start from")


#: What ``replay --plot --format`` and ``replay --export`` write.
FIGURE_FORMATS = ("png", "svg", "pdf")
#: ``parquet`` needs pyarrow (170 MB installed): an optional extra, ``rdlmpc[parquet]``, checked before
#: anything is read (:func:`~rdlmpc.launch.export.parquet_module`).
EXPORT_FORMATS = ("csv", "parquet")


class _ExportAction(argparse.Action):
    """``--export FORMAT DIR`` with FORMAT checked like a ``choices`` option."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        fmt, _ = values
        if fmt not in EXPORT_FORMATS:
            parser.error(f"argument --export: invalid choice: {fmt!r} (choose from "
                         f"{', '.join(repr(f) for f in EXPORT_FORMATS)})")
        setattr(namespace, self.dest, tuple(values))


#: The live view's defaults (``launch.live``): Foxglove's own default port, and this machine only
#: (``--live-host`` to show it on a LAN).
LIVE_PORT = 8765
LIVE_HOST = "127.0.0.1"


def _port(text: str) -> int:
    """A TCP port 1..65535 (argparse type: a bad one is argparse's one-line error)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 1..65535, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1..65535, got {port}")
    return port


def _live_port_free(host: str, port: int) -> None:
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
                raise ConfigError(f"--live: {host}:{port} is already in use; choose another port "
                                  f"(--live PORT)") from None
            raise ConfigError(f"--live: cannot listen on {host}:{port}: {exc.strerror or exc}") from None


def _live_available() -> None:
    """foxglove-sdk is installed (found, not imported: the launcher itself never imports it)."""
    from importlib.util import find_spec

    if find_spec("foxglove") is None:
        raise ConfigError("--live: needs foxglove-sdk, which is not installed (pip install 'rdlmpc[live]')")


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (argparse prints the whole usage block first)."""

    def error(self, message: str):  # type: ignore[override]
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def parser() -> argparse.ArgumentParser:
    """The whole command line, declared in one place: long, but one statement per option, read top to
    bottom as the CLI's reference (splitting it would scatter the options of one command)."""
    ap = _Parser(prog="rdlmpc", description="Robust distributed Lasso-MPC over Zenoh")
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="a real multi-process run over Zenoh, recorded to MCAP")
    r.add_argument("--config", help="TOML config file")
    r.add_argument("--preset", default=None, help=f"named preset, one of {', '.join(PRESETS)} (default: paper); "
                                                  "not with --config")
    r.add_argument("--method", choices=METHODS)
    r.add_argument("--agents", type=int, help="number of agents N (scales the preset's generator)")
    r.add_argument("--duration", type=float, help="simulated seconds")
    r.add_argument("--mode", choices=MODES)
    r.add_argument("--seed", type=int)
    r.add_argument("--out", default="runs/run.mcap", help="MCAP file to write (default runs/run.mcap)")
    r.add_argument("--overwrite", action="store_true", help="replace --out if it exists (default: refuse)")
    r.add_argument("--connect", help="use this Zenoh router instead of the embedded one")
    r.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, access control)")
    r.add_argument("--deploy", metavar="DIR",
                   help="with --connect: the folder `rdlmpc deploy` wrote; each node logs in with its own "
                        "DIR/<node>.json5")
    r.add_argument("--strict-realtime", action="store_true",
                   help="refuse a real-time run that this machine cannot keep up with (default: a warning)")
    r.add_argument("--insecure", action="store_true",
                   help="no authentication or access control on the embedded router (anybody who reaches it can "
                        "steer the run); default: per-run credentials and an ACL")
    r.add_argument("--live", nargs="?", type=_port, const=LIVE_PORT, metavar="PORT",
                   help=f"serve the run's channels live over the Foxglove WebSocket protocol on PORT (default "
                        f"{LIVE_PORT}), read-only; needs the `live` extra (pip install 'rdlmpc[live]')")
    r.add_argument("--live-host", default=LIVE_HOST, metavar="HOST",
                   help=f"address the live view listens on (default {LIVE_HOST}: this machine only)")
    r.add_argument("--agents-per-process", type=int, default=1, metavar="K", help="opt-in: K agents to an OS process, "
                   "each with its own Zenoh session and loop (default 1: one each; docs/performance.md)")
    r.add_argument("--quiet", action="store_true")

    s = sub.add_parser("simulate", help="the in-process reference loop (no network)")
    s.add_argument("--config")
    s.add_argument("--preset", default=None)
    s.add_argument("--method", choices=METHODS)
    s.add_argument("--agents", type=int)
    s.add_argument("--duration", type=float)
    s.add_argument("--seed", type=int)

    for role, text in (("agent", "one link's agent"), ("agents", "several links' agents in one process"),
                       ("plant", "the plant"), ("central", "the C-MPC controller"), ("record", "the MCAP recorder"),
                       ("live", "the live view (Foxglove WebSocket)")):
        p = sub.add_parser(role, help=f"run {text} alone against a router")
        _node_common(p, hosts=role == "agents")
        if role in ("agent", "agents"):  # agents: one process for several links (launch/hosts.py)
            p.add_argument("--links" if role == "agents" else "--link", type=int, required=True,
                           nargs="+" if role == "agents" else None)
        if role == "record":
            p.add_argument("--out", required=True)
        if role == "live":
            p.add_argument("--port", type=_port, default=LIVE_PORT, help=f"WebSocket port (default {LIVE_PORT})")
            p.add_argument("--host", default=LIVE_HOST, help=f"address to listen on (default {LIVE_HOST})")
        if role == "plant":
            p.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder")

    c = sub.add_parser("compare", help="all four methods through the real runtime: Table 1, Figs 2-5, results.md")
    c.add_argument("--config")
    c.add_argument("--preset", default=None)
    c.add_argument("--seeds", type=int, default=5, help="seeds 0..M-1 (default 5)")
    c.add_argument("--duration", type=float)
    c.add_argument("--methods", nargs="+", choices=COMPARE_METHODS, default=list(COMPARE_METHODS))
    c.add_argument("--out", default="runs/compare", help="output directory (default runs/compare)")
    c.add_argument("--reuse", action="store_true", help="read OUT/runs recordings of the same config, not run again")
    c.add_argument("--robustness", action="store_true", help="RD-LMPC, C-MPC per alpha(t) family: bound, fallbacks")
    c.add_argument("--scale", action="store_true", help="the scale study: N = 3, 6, 12, 24, 48")
    c.add_argument("--sizes", type=int, nargs="+", default=[3, 6, 12, 24, 48], help="N for --scale")
    c.add_argument("--format", nargs="+", choices=FIGURE_FORMATS, default=["png"],
                   help="figure formats besides the PNGs results.md shows (svg, pdf)")
    c.add_argument("--quiet", action="store_true")
    add_stress_options(c)

    ro = sub.add_parser("router", help="the launcher's Zenoh router alone, for nodes started by hand")
    ro.add_argument("--port", type=int, default=7447, help="TCP port on 127.0.0.1 (0: a free one)")
    ro.add_argument("--host", default="127.0.0.1", help="address to listen on (a LAN address for many machines)")
    ro.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help="explicit listen endpoint(s), e.g. tls/10.0.0.1:7447 (overrides --host/--port)")
    ro.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, access control)")

    dp = sub.add_parser("deploy", help="router and node Zenoh configs (credentials, access control) for a router "
                                       "of your own, for the config's system")
    dp.add_argument("--config")
    dp.add_argument("--preset", default=None)
    dp.add_argument("--agents", type=int)
    dp.add_argument("--out", required=True, help="directory to write router.json5, users.txt and <node>.json5 into")

    cf = sub.add_parser("config", help="the configuration: every key with its value, unit and help; the JSON Schema")
    csub = cf.add_subparsers(dest="config_cmd", required=True)
    sh = csub.add_parser("show", help="the complete effective config of a run: every key, value, unit, help")
    sh.add_argument("--config", help="TOML config file")
    sh.add_argument("--preset", default=None, help=f"named preset, one of {', '.join(PRESETS)} (default: paper)")
    sh.add_argument("--agents", type=int, help="scale the generator to N agents, as `rdlmpc run --agents N`")
    form = sh.add_mutually_exclusive_group()
    form.add_argument("--toml", action="store_true", help="as a TOML file that `--config` reads back")
    form.add_argument("--markdown", action="store_true",
                      help="the reference of every table with defaults (docs/config.md)")
    sc = csub.add_parser("schema", help="the JSON Schema of a config file, for editors (docs/config.schema.json)")
    sc.add_argument("--out", help="write it to this file instead of stdout")
    ly = csub.add_parser("layout", help="a Foxglove layout for the config's recordings (docs/foxglove/)")
    ly.add_argument("--config", help="TOML config file")
    ly.add_argument("--preset", default=None, help=f"named preset, one of {', '.join(PRESETS)} (default: paper)")
    ly.add_argument("--agents", type=int, help="scale the generator to N agents, as `rdlmpc run --agents N`")
    ly.add_argument("--out", help="write it to this file instead of stdout")

    rp = sub.add_parser("replay", help="summarise (and plot) a recorded run; exit 7: the file is truncated, 8: damaged")
    rp.add_argument("file")
    rp.add_argument("--plot", metavar="DIR", help="write figures: per agent true and estimated state, input with "
                                                 "its bounds, gamma(t) and V(t); an all-agents overview")
    rp.add_argument("--format", nargs="+", choices=FIGURE_FORMATS, default=["png"],
                    help="figure file format(s) for --plot (default png)")
    rp.add_argument("--export", nargs=2, metavar=("FORMAT", "DIR"), action=_ExportAction,
                    help="write the recorded arrays (every state, estimate, input, certificate per tick) into "
                         "DIR: FORMAT is csv (RUN.csv and RUN.columns.csv, units and meanings) or parquet "
                         "(RUN.parquet, units and meanings in the field metadata; needs rdlmpc[parquet])")
    rp.add_argument("--republish", action="store_true", help="put the recorded messages back on Zenoh")
    rp.add_argument("--speed", type=float, default=1.0, help="time scale of --republish (0: as fast as possible)")
    rp.add_argument("--connect", help="router for --republish (default: an embedded one)")
    rp.add_argument("--zenoh-config", help="Zenoh JSON5 config file for --republish")
    add_views_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error, already printed as one line
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return _dispatch(args)
    except ConfigError as exc:
        return _error(exc, EXIT_USAGE)
    except RunFailed as exc:
        return _error(exc, EXIT_FAILED)
    except FileNotFoundError as exc:
        return _error(f"no such file: {exc.filename}", EXIT_USAGE)
    except OSError as exc:  # a file that vanished or filled the disk mid-run
        return _error(f"{exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}", EXIT_FAILED)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if type(exc).__name__ == "ZError":  # a refused or unreachable router
            return _error(f"zenoh: {exc}", EXIT_FAILED)
        if os.environ.get(DEBUG_ENV):
            raise
        return _error(f"unexpected {type(exc).__name__}: {exc} (set {DEBUG_ENV}=1 for the traceback)", EXIT_FAILED)
    except BaseException as exc:
        # A Rust panic inside Zenoh surfaces as pyo3's PanicException, a BaseException.
        if type(exc).__name__ != "PanicException" or os.environ.get(DEBUG_ENV):
            raise
        return _error(f"zenoh panicked: {exc}", EXIT_FAILED)


def _error(exc: BaseException | str, code: int) -> int:
    print(f"rdlmpc: error: {_one_line(str(exc))}", file=sys.stderr)
    return code


def _dispatch(args: argparse.Namespace) -> int:
    """Run the command ``args.cmd``; anything else is one of the nodes."""
    commands = {"run": _run, "compare": _compare, "simulate": _simulate, "replay": _replay, "config": _config_cmd,
                "deploy": _deploy, "router": _router, "views": lambda a: views_command(a, _recording)}
    return commands.get(args.cmd, _node)(args)


def _replay(args: argparse.Namespace) -> int:
    """``rdlmpc replay``: every argument checked before the file is read, then the summary and
    what was asked for (figures, export, republishing), and last the recorded run's control verdict."""
    from .delivery import replay_exit
    from .replay import format_summary, summarise
    from .replay_plot import plot

    _recording(args.file)
    if args.plot:
        _output_dir(args.plot, "--plot")
    if args.export:
        if args.export[0] == "parquet":  # before the directory is made: nothing is done without it
            from .export import parquet_module

            try:
                parquet_module()
            except ImportError as exc:
                raise ConfigError(str(exc)) from None
        _output_dir(args.export[1], "--export")
    if args.republish:
        if args.speed < 0:
            raise ConfigError(f"--speed: must be >= 0, got {args.speed:g}")
        _zenoh_config(args.zenoh_config)
        _endpoints([args.connect] if args.connect else None, "--connect")
    try:
        summary = summarise(args.file)
    except ValueError as exc:  # ProtocolError too: a file that is MCAP but not an rdlmpc recording
        raise ConfigError(f"replay: {args.file}: {exc}") from None
    print(format_summary(summary))
    if args.plot:
        for f in plot(args.file, args.plot, formats=tuple(args.format)):
            print(f"wrote {f}")
    if args.export:
        from .export import export

        for f in export(args.file, args.export[1], args.export[0]):
            print(f"wrote {f}")
    if args.republish:
        from .republish import republish

        n = republish(args.file, args.connect, speed=args.speed, zenoh_config=args.zenoh_config)
        print(f"republished {n} samples")
    return replay_exit(summary, args.file)


def _node(args: argparse.Namespace) -> int:
    """A node alone (``agent``, ``central``, ``plant``, ``record``, ``live``)."""
    from ..protocol.transport import setup_logging

    _die_with_launcher()

    for path in args.zenoh_config if isinstance(args.zenoh_config, list) else [args.zenoh_config]:
        _zenoh_config(path)
    _endpoints([args.connect], "--connect")
    cfg = _load_any(args.config)
    connect = [args.connect]
    if args.cmd == "agents":
        from .hosts import run_hosts
        return run_hosts(cfg, args.links, args.run, connect, args.zenoh_config)
    if args.cmd == "agent":
        from ..agents.node import run_agent

        setup_logging(f"agent-{args.link}")
        return run_agent(cfg, args.link, args.run, connect, args.zenoh_config)
    if args.cmd == "central":
        from ..agents.node import run_central

        setup_logging("central")
        return run_central(cfg, args.run, connect, args.zenoh_config)
    if args.cmd == "plant":
        from ..plant.node import run_plant

        setup_logging("plant")
        return run_plant(cfg, args.run, connect, zenoh_config=args.zenoh_config, with_recorder=not args.no_recorder)
    if args.cmd == "record":
        from .recorder import run_recorder

        setup_logging("recorder")
        return run_recorder(cfg, args.run, connect, args.out, zenoh_config=args.zenoh_config)
    if args.cmd == "live":
        from .live import run_live

        setup_logging("live")
        return run_live(cfg, args.run, connect, host=args.host, port=args.port, zenoh_config=args.zenoh_config)
    raise AssertionError(args.cmd)


def _run(args: argparse.Namespace) -> int:
    """``rdlmpc run``: the launcher, then the recording's summary and its control verdict."""
    from .outcome import control_exit
    from .replay import format_summary, summarise
    from .run import launch

    cfg = _config(args)
    _zenoh_config(args.zenoh_config)
    _endpoints([args.connect] if args.connect else None, "--connect")
    live = None
    if args.live is not None:
        _live_port_free(args.live_host, args.live)
        _live_available()
        live = (args.live_host, args.live)
    try:
        res = launch(cfg, Path(args.out), connect=args.connect, zenoh_config=args.zenoh_config,
                     progress=not args.quiet, insecure=args.insecure, overwrite=args.overwrite,
                     deploy=Path(args.deploy) if args.deploy else None, strict_realtime=args.strict_realtime,
                     live=live, agents_per_process=args.agents_per_process)
    except RuntimeError as exc:  # the embedded router could not listen (EmbeddedRouter, after its attempts)
        if "could not open a Zenoh router" not in str(exc):
            raise
        raise RunFailed(f"run: {exc}") from None
    summary = summarise(args.out) if Path(args.out).exists() else None
    if summary is not None:
        print(format_summary(summary))
    print(f"recording: {res.out}  ({res.wall:.1f} s wall)")
    if not res.completed:
        print(f"rdlmpc: run did not complete: {res.reason}", file=sys.stderr)
        return 1
    return control_exit(summary.verdict if summary else None, cfg.run.on_control_failure)


def _compare(args: argparse.Namespace) -> int:
    """``rdlmpc compare``: Table 1 and the figures, the scaling table, or the robustness table."""
    from .compare import Interrupted

    try:
        return stress_command(args, _config, _output_dir) if args.stress is not None else _compare_runs(args)
    except Interrupted as exc:
        # a second Ctrl-C is not needed, and nothing is reported from a comparison cut short
        raise RunFailed(f"compare: {exc}; the finished runs are in {args.out}/ (--reuse reads them "
                        "instead of running them again)") from None


def _compare_runs(args: argparse.Namespace) -> int:
    from .compare import compare_exit, run_all, table1, write_results

    cfg = _config(args)
    if args.seeds < 1:
        raise ConfigError(f"--seeds: need at least 1, got {args.seeds}")
    if args.scale and any(n < 1 for n in args.sizes):
        raise ConfigError(f"--sizes: every N must be >= 1, got {args.sizes}")
    out = _output_dir(args.out, "--out")
    seeds = list(range(args.seeds))
    if args.scale:
        from .compare import run_scale, scale_table

        srows = run_scale(cfg, args.sizes, out, tuple(args.methods), progress=not args.quiet)
        text = scale_table(srows)
        (out / "scale.md").write_text(text + "\n")
        print(text)
        return 0
    if args.robustness:
        from ..plant.uncertainty import ALPHA_KINDS
        from .compare import robustness_table

        fams = {}
        for kind in ALPHA_KINDS:
            # constant at each agent's last vertex (the chain's alpha = 1), switching at every sample:
            # the hard cases of each family
            fam = {"kind": kind, "hold": 1 if kind == "switching" else cfg.uncertainty.hold,
                   "vertex": -1 if kind == "constant" else None, "weights": None}
            fcfg = cfg.replace(uncertainty=fam)
            fams[kind] = run_all(fcfg, seeds, out / kind, (Method.RD_LMPC, Method.C_MPC), progress=not args.quiet,
                                 reuse=args.reuse)
        text = robustness_table(fams, float(cfg.system_spec.u_max_vector().max()))
        (out / "robustness.md").write_text(text + "\n")
        print(text)
        return compare_exit([r for rs in fams.values() for r in rs], cfg.run.on_control_failure)
    rows = run_all(cfg, seeds, out, tuple(args.methods), progress=not args.quiet, reuse=args.reuse)
    print(table1(rows))
    print(f"wrote {write_results(rows, cfg, seeds, out, tuple(args.format))}")
    return compare_exit(rows, cfg.run.on_control_failure)


def _simulate(args: argparse.Namespace) -> int:
    """``rdlmpc simulate``: the reference loop in one process (launch/outcome.py)."""
    from .outcome import simulate_command

    return simulate_command(_config(args))


def _deploy(args: argparse.Namespace) -> int:
    """``rdlmpc deploy``: the router's and each node's config files."""
    from ..protocol.security import deployment_files

    cfg = _config(args)
    files = deployment_files(_output_dir(args.out, "--out"), cfg.n_agents, cfg.run.method.centralized)
    for f in files:
        print(f"wrote {f}")
    print(f"start the router with: rdlmpc router --host <address> --zenoh-config {Path(args.out) / 'router.json5'}; "
          f"then: rdlmpc run --connect tcp/<address>:<port> --deploy {args.out} (or give each node its own "
          "<node>.json5 with --zenoh-config)")
    return 0


def _config_cmd(args: argparse.Namespace) -> int:
    import json

    from ..protocol import configref

    if args.config_cmd in ("schema", "layout"):
        if args.config_cmd == "layout":
            from .foxglove import layout

            text = json.dumps(layout(_config(args).system_spec), indent=1) + "\n"
        else:
            text = json.dumps(configref.json_schema(), indent=2) + "\n"
        if args.out:
            try:
                Path(args.out).write_text(text)
            except OSError as exc:
                raise ConfigError(f"--out: cannot write {args.out}: {exc.strerror or exc}") from None
            print(f"wrote {args.out}")
        else:
            sys.stdout.write(text)
        return 0
    if args.markdown:
        print(configref.markdown())
        return 0
    cfg = _config(args)
    print(configref.to_toml(cfg) if args.toml else configref.format_reference(configref.reference(cfg)))
    return 0


def _router(args: argparse.Namespace) -> int:
    """``rdlmpc router``: listen until SIGINT/SIGTERM; a busy port is one line, not a Zenoh error."""
    from .supervisor import shutdown_signals
    from ..protocol.zenohcfg import EmbeddedRouter

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port: expected 0..65535, got {args.port}")
    _zenoh_config(args.zenoh_config)
    _endpoints(args.listen, "--listen")
    where = ", ".join(args.listen) if args.listen else f"{args.host}:{args.port}"
    try:
        if args.listen:
            import zenoh

            from ..protocol.zenohcfg import router_config

            session = zenoh.open(router_config(args.listen, zenoh_config_file=args.zenoh_config))
            endpoint = ", ".join(args.listen)
        else:
            router = EmbeddedRouter(args.port or None, host=args.host, zenoh_config_file=args.zenoh_config).open()
            session, endpoint = router.session, router.endpoint
    except Exception as exc:  # zenoh.ZError, or EmbeddedRouter's RuntimeError after its attempts
        text = str(exc)
        if "Address already in use" in text:
            raise RunFailed(f"router: {where} is already in use (another rdlmpc router, zenohd or rmw_zenoh's "
                            "router listens there); choose another --port, or --port 0 for a free one") from None
        raise RunFailed(f"router: could not listen on {where}: {_one_line(text)}") from None
    with shutdown_signals(raise_on_repeat=False) as stop:
        try:
            print(f"router listening on {endpoint}", flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
