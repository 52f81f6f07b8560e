"""The ``rdlmpc`` command line, declared in one place: every subcommand and its options.

Options that several commands share are declared once, by one helper each (as zenoh-python's
examples share ``common.add_config_arguments``): :func:`add_router_options` (``--connect``,
``--zenoh-config``) and :func:`add_config_options` (``--config``, ``--preset``, ``--agents``).
What each command does with its options is in :mod:`~rdlmpc.launch.commands` and
:mod:`~rdlmpc.launch.node_cmd`.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys
from importlib import metadata

from ..agents.methods import METHODS
from ..protocol.config import MODES, PRESETS
from .deploy import DEFAULT_DAYS as DEPLOY_DAYS
from .inputs import EXIT_USAGE, HOSTS_TIMEOUT
from .stress_report import add_options as add_stress_options
from .variants import COMPARE_METHODS
from .views import add_parser as add_views_parser

#: What ``replay --plot --format`` and ``replay --export`` write.
FIGURE_FORMATS = ("png", "svg", "pdf")
#: ``parquet`` needs pyarrow (large: an optional extra), ``rdlmpc[parquet]``, checked before
#: anything is read (:func:`~rdlmpc.launch.export.parquet_module`).
EXPORT_FORMATS = ("csv", "parquet")
#: The live view's defaults (``launch.live``): Foxglove's own default port, and this machine only
#: (``--live-host`` to show it on a LAN).
LIVE_PORT = 8765
LIVE_HOST = "127.0.0.1"
#: The node commands, each one node (or, ``agents``, several links' agents) alone against a router.
NODE_COMMANDS = {
    "agent": "one link's agent",
    "agents": "several links' agents in one process",
    "plant": "the plant",
    "central": "the C-MPC controller",
    "record": "the MCAP recorder",
    "live": "the live view (Foxglove WebSocket)",
}
#: ``rdlmpc router``'s default port, Zenoh's own.
ROUTER_PORT = 7447
#: ``compare --scale``'s default sizes N.
SCALE_SIZES = (3, 6, 12, 24, 48)


class _ExportAction(argparse.Action):
    """``--export FORMAT DIR`` with FORMAT checked like a ``choices`` option."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        fmt, _ = values
        if fmt not in EXPORT_FORMATS:
            parser.error(
                f"argument --export: invalid choice: {fmt!r} (choose from {', '.join(repr(f) for f in EXPORT_FORMATS)})"
            )
        setattr(namespace, self.dest, tuple(values))


def port_number(text: str) -> int:
    """A TCP port 1..65535 (argparse type: a bad one is argparse's one-line error)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 1..65535, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1..65535, got {port}")
    return port


#: How alike a misspelt choice and a real one must be for a suggestion (difflib's ratio, its default).
SUGGEST_CUTOFF = 0.6


def did_you_mean(message: str) -> str:
    """argparse's ``invalid choice: 'X' (choose from ...)`` with the closest choice suggested, if one is close
    (``rdlmpc replya``: did you mean 'replay'?); any other message as it is."""
    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if not m:
        return message
    close = difflib.get_close_matches(m.group(1), re.findall(r"'([^']*)'", m.group(2)), n=1, cutoff=SUGGEST_CUTOFF)
    return f"{message}; did you mean {close[0]!r}?" if close else message


def version() -> str:
    """``rdlmpc <version>`` of the installed distribution."""
    try:
        return f"rdlmpc {metadata.version('rdlmpc')}"
    except metadata.PackageNotFoundError:  # run from a checkout that pip never installed
        return "rdlmpc (not installed: no version)"


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (argparse prints the whole usage block first) and a
    misspelt command or choice answered with the closest one (:func:`did_you_mean`)."""

    def error(self, message: str):  # type: ignore[override]
        print(f"{self.prog}: error: {did_you_mean(message)} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def add_router_options(
    p: argparse.ArgumentParser,
    connect: str | None,
    *,
    required: bool = False,
    several: bool = False,
    zenoh_config: str = "Zenoh JSON5 config file (TLS, access control)",
) -> None:
    """``--connect`` (help ``connect``; none if None) and ``--zenoh-config``: how a command reaches a router.
    ``several``: one Zenoh config per agent of a host process (``rdlmpc agents``)."""
    if connect is not None:
        p.add_argument("--connect", required=required, help=connect)
    p.add_argument("--zenoh-config", nargs="+" if several else None, help=zenoh_config)


def add_config_options(p: argparse.ArgumentParser, *, agents: bool = True) -> None:
    """``--config`` or ``--preset`` (read by :func:`~rdlmpc.launch.inputs.config_from_args`), and ``--agents``."""
    p.add_argument("--config", help="TOML config file")
    p.add_argument(
        "--preset", default=None, help=f"named preset, one of {', '.join(PRESETS)} (default: paper); not with --config"
    )
    if agents:
        p.add_argument("--agents", type=int, help="number of agents N (scales the preset's generator)")


def parser() -> argparse.ArgumentParser:
    """The whole command line: one statement per option, read top to bottom as the CLI's reference."""
    ap = _Parser(prog="rdlmpc", description="Robust distributed Lasso-MPC over Zenoh")
    ap.add_argument("--version", action="version", version=version())
    sub = ap.add_subparsers(dest="cmd", required=True)
    _run(sub)
    s = sub.add_parser("simulate", help="the in-process reference loop (no network)")
    add_config_options(s)
    s.add_argument("--method", choices=METHODS)
    s.add_argument("--duration", type=float)
    s.add_argument("--seed", type=int)
    _nodes(sub)
    _host(sub)
    _compare(sub)
    _setup(sub)
    _replay(sub)
    add_views_parser(sub)
    return ap


def _run(sub) -> None:
    r = sub.add_parser("run", help="a real multi-process run over Zenoh, recorded to MCAP")
    add_config_options(r)
    r.add_argument("--method", choices=METHODS)
    r.add_argument("--duration", type=float, help="simulated seconds")
    r.add_argument("--mode", choices=MODES)
    r.add_argument("--seed", type=int)
    r.add_argument("--out", default="runs/run.mcap", help="MCAP file to write (default runs/run.mcap)")
    r.add_argument("--overwrite", action="store_true", help="replace --out if it exists (default: refuse)")
    add_router_options(r, "use this Zenoh router instead of the embedded one")
    r.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="with --deploy: start the deployment's router here, listening on ENDPOINT (e.g. tls/10.0.0.1:7447), "
        "from DIR/router.json5 (its users, access control and certificate), instead of the embedded one; this "
        "machine's nodes and the hosts' connect to it",
    )
    r.add_argument(
        "--deploy",
        metavar="DIR",
        help="with --connect or --listen: the folder `rdlmpc deploy` wrote; each node logs in with its own "
        "DIR/<node>.json5",
    )
    r.add_argument(
        "--strict-realtime",
        action="store_true",
        help="refuse a real-time run that this machine cannot keep up with (default: a warning)",
    )
    r.add_argument(
        "--insecure",
        action="store_true",
        help="no authentication or access control on the embedded router (anybody who reaches it can "
        "steer the run); default: per-run credentials and an ACL",
    )
    r.add_argument(
        "--live",
        nargs="?",
        type=port_number,
        const=LIVE_PORT,
        metavar="PORT",
        help=f"serve the run's channels live over the Foxglove WebSocket protocol on PORT (default "
        f"{LIVE_PORT}), read-only; needs the `live` extra (pip install 'rdlmpc[live]')",
    )
    r.add_argument(
        "--live-host",
        default=LIVE_HOST,
        metavar="HOST",
        help=f"address the live view listens on (default {LIVE_HOST}: this machine only)",
    )
    r.add_argument(
        "--agents-per-process",
        type=int,
        default=1,
        metavar="K",
        help="opt-in: K agents to an OS process, "
        "each with its own Zenoh session and loop (default 1: one each; docs/performance.md)",
    )
    r.add_argument(
        "--hosts",
        metavar="HOSTS.TOML",
        help="place agents on other machines: [host.NAME] tables with "
        "links = [...], each run by `rdlmpc host --name NAME` there; needs --deploy, and --listen "
        "(the deployment's router, started here) or --connect "
        "(docs/tutorials/many-machines.md)",
    )
    r.add_argument(
        "--host",
        action="append",
        metavar="NAME=LINKS",
        help="the same as a hosts file's [host.NAME], on the command line: b=4,5,6,7 or b=4-7 (repeatable)",
    )
    r.add_argument(
        "--hosts-timeout",
        type=float,
        default=HOSTS_TIMEOUT,
        metavar="S",
        help=f"how long to wait for every host to show up (default {HOSTS_TIMEOUT:g} s; then exit 3)",
    )
    r.add_argument(
        "--router-per-host",
        action="store_true",
        help="with --hosts: each host opens a router of its own for the run (deploy's hosts/NAME/router-NAME.json5), "
        "linked to this run's router, and its agents connect to it: their messages to each other stay on their "
        "machine and each message crosses the network once per machine (docs/tutorials/many-machines.md)",
    )
    r.add_argument("--quiet", action="store_true")


def _host(sub) -> None:
    h = sub.add_parser(
        "host", help="the daemon of one machine of a many-machine run: runs the agents `rdlmpc run --hosts` gives it"
    )
    h.add_argument(
        "--name", required=True, help="this host's name, as the hosts file and `rdlmpc deploy --host` name it"
    )
    add_router_options(
        h,
        "the run's router, e.g. tcp/10.0.0.1:7447",
        required=True,
        zenoh_config="this host's own file: host-NAME.json5 from `rdlmpc deploy --host NAME=...`",
    )
    h.add_argument("--dir", help="where the runs' files go while they run (default: the temporary directory)")


def _nodes(sub) -> None:
    for role, text in NODE_COMMANDS.items():
        p = sub.add_parser(role, help=f"run {text} alone against a router")
        p.add_argument("--config", required=True, help="the run's config (TOML, or the launcher's config.json)")
        p.add_argument("--run", required=True, help="run id (the Zenoh namespace)")
        add_router_options(
            p,
            "router endpoint, e.g. tcp/127.0.0.1:7447",
            required=True,
            several=role == "agents",
            zenoh_config="Zenoh JSON5 config file(s) to start from",
        )
        if role == "agent":
            p.add_argument("--link", type=int, required=True)
        if role == "agents":  # one process for several links (launch/hosts.py)
            p.add_argument("--links", type=int, required=True, nargs="+")
        if role == "record":
            p.add_argument("--out", required=True)
        if role == "live":
            p.add_argument("--port", type=port_number, default=LIVE_PORT, help=f"WebSocket port (default {LIVE_PORT})")
            p.add_argument("--host", default=LIVE_HOST, help=f"address to listen on (default {LIVE_HOST})")
        if role == "plant":
            p.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder")


def _compare(sub) -> None:
    c = sub.add_parser("compare", help="all four methods through the real runtime: Table 1, Figs 2-5, results.md")
    add_config_options(c, agents=False)
    c.add_argument("--seeds", type=int, default=5, help="seeds 0..M-1 (default 5)")
    c.add_argument("--duration", type=float)
    c.add_argument("--methods", nargs="+", choices=COMPARE_METHODS, default=list(COMPARE_METHODS))
    c.add_argument("--out", default="runs/compare", help="output directory (default runs/compare)")
    c.add_argument("--reuse", action="store_true", help="read OUT/runs recordings of the same config, not run again")
    c.add_argument("--robustness", action="store_true", help="RD-LMPC, C-MPC per alpha(t) family: bound, fallbacks")
    c.add_argument("--scale", action="store_true", help=f"the scale study: N = {', '.join(map(str, SCALE_SIZES))}")
    c.add_argument("--sizes", type=int, nargs="+", default=list(SCALE_SIZES), help="N for --scale")
    c.add_argument(
        "--format",
        nargs="+",
        choices=FIGURE_FORMATS,
        default=["png"],
        help="figure formats besides the PNGs results.md shows (svg, pdf)",
    )
    c.add_argument("--quiet", action="store_true")
    add_stress_options(c)


def _setup(sub) -> None:
    """``router``, ``deploy`` and ``config``: what a run needs before it starts."""
    for change in ("join", "leave"):
        pj = sub.add_parser(change, help=f"ask a running run's plant for the {change} of an agent (plug and play)")
        pj.add_argument(
            "run",
            help="the run's recording (RUN.mcap: its launcher takes the request on a socket "
            "only its user can open), or with --connect its run id (the Zenoh namespace)",
        )
        pj.add_argument("--agent", required=True, help="the agent's name")
        if change == "join":
            pj.add_argument("--x0", type=float, nargs="+", help="its state as it joins (default: its x0)")
        add_router_options(
            pj,
            "the run's router endpoint, e.g. tcp/127.0.0.1:7447 (a router of your own; the "
            "request goes as the launcher, with its credentials from the environment)",
        )
    ro = sub.add_parser("router", help="the launcher's Zenoh router alone, for nodes started by hand")
    ro.add_argument(
        "--port", type=int, default=ROUTER_PORT, help=f"TCP port on --host (default {ROUTER_PORT}; 0: a free one)"
    )
    ro.add_argument("--host", default="127.0.0.1", help="address to listen on (a LAN address for many machines)")
    ro.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="explicit listen endpoint(s), e.g. tls/10.0.0.1:7447 (overrides --host/--port)",
    )
    add_router_options(
        ro,
        "another router to link to, e.g. tcp/10.0.0.1:7447: a host's own router (with --listen "
        "unixsock-stream/PATH and deploy's hosts/NAME/router-NAME.json5) linked to the run's",
    )

    dp = sub.add_parser(
        "deploy",
        help="router and node Zenoh configs (credentials, access control) for a router "
        "of your own, for the config's system",
    )
    add_config_options(dp)
    dp.add_argument(
        "--out",
        required=True,
        help="directory to write router.json5, users.txt and <node>.json5 into (every file 0600)",
    )
    dp.add_argument(
        "--tls",
        action="store_true",
        help="also a CA, the router's certificate and one client certificate per node, inlined into "
        "the JSON5 files with mutual TLS on (start the router with --listen tls/<address>:7447)",
    )
    dp.add_argument(
        "--address",
        action="append",
        metavar="ADDR",
        help="with --tls: an IP address or DNS name the nodes reach the router by (repeatable; "
        "127.0.0.1 and localhost are always in its certificate)",
    )
    dp.add_argument("--days", type=int, default=DEPLOY_DAYS, help="with --tls: validity of the certificates, days")
    dp.add_argument(
        "--host",
        action="append",
        metavar="NAME=NODES",
        help="put these nodes' files (names, or link numbers for agents: b=2,3) in OUT/hosts/NAME/ "
        "only, one folder per machine (repeatable; the other nodes go to OUT/hosts/main/)",
    )

    cf = sub.add_parser("config", help="the configuration: every key with its value, unit and help; the JSON Schema")
    csub = cf.add_subparsers(dest="config_cmd", required=True)
    sh = csub.add_parser("show", help="the complete effective config of a run: every key, value, unit, help")
    add_config_options(sh)
    form = sh.add_mutually_exclusive_group()
    form.add_argument("--toml", action="store_true", help="as a TOML file that `--config` reads back")
    form.add_argument(
        "--markdown", action="store_true", help="the reference of every table with defaults (docs/config.md)"
    )
    sc = csub.add_parser("schema", help="the JSON Schema of a config file, for editors (docs/config.schema.json)")
    sc.add_argument("--out", help="write it to this file instead of stdout")
    ly = csub.add_parser("layout", help="a Foxglove layout for the config's recordings (docs/foxglove/)")
    add_config_options(ly)
    ly.add_argument("--out", help="write it to this file instead of stdout")


def _replay(sub) -> None:
    rp = sub.add_parser("replay", help="summarise (and plot) a recorded run; exit 7: the file is truncated, 8: damaged")
    rp.add_argument("file")
    rp.add_argument(
        "--plot",
        metavar="DIR",
        help="write figures: per agent true and estimated state, input with "
        "its bounds, gamma(t) and V(t); an all-agents overview",
    )
    rp.add_argument(
        "--format",
        nargs="+",
        choices=FIGURE_FORMATS,
        default=["png"],
        help="figure file format(s) for --plot (default png)",
    )
    rp.add_argument(
        "--export",
        nargs=2,
        metavar=("FORMAT", "DIR"),
        action=_ExportAction,
        help="write the recorded arrays (every state, estimate, input, certificate per tick) into "
        "DIR: FORMAT is csv (RUN.csv and RUN.columns.csv, units and meanings) or parquet "
        "(RUN.parquet, units and meanings in the field metadata; needs rdlmpc[parquet])",
    )
    rp.add_argument("--republish", action="store_true", help="put the recorded messages back on Zenoh")
    rp.add_argument("--speed", type=float, default=1.0, help="time scale of --republish (0: as fast as possible)")
    add_router_options(
        rp, "router for --republish (default: an embedded one)", zenoh_config="Zenoh JSON5 config file for --republish"
    )
