"""What each user command does once its options are parsed (:mod:`~rdlmpc.launch.parser`): ``run``,
``compare``, ``simulate``, ``replay``, ``views``, ``deploy``, ``config`` and ``router``.

Every path and option is checked (:mod:`~rdlmpc.launch.inputs`) before anything starts or is read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..agents.methods import Method
from ..plant.validate import ConfigError
from .deploy import deploy_command, open_router
from .inputs import (
    RunFailed,
    config_from_args,
    endpoints,
    live_available,
    live_port_free,
    one_line,
    output_dir,
    recording,
    zenoh_config_file,
)
from .stress_report import command as stress_command
from .views import command as views_command

#: How often ``rdlmpc router`` looks at its stop flag [s] (a signal also wakes it at once).
ROUTER_POLL = 0.5


def run_command(args: argparse.Namespace) -> int:
    """``rdlmpc run``: the launcher, then the recording's summary and its control verdict."""
    from .outages import outage_lines
    from .outcome import control_exit
    from .replay import summarise
    from .run import launch
    from .summary_text import format_summary

    cfg = config_from_args(args)
    zenoh_config_file(args.zenoh_config)
    endpoints([args.connect] if args.connect else None, "--connect")
    endpoints([args.listen] if args.listen else None, "--listen")
    hosts = _hosts(args, cfg)
    live = None
    if args.live is not None:
        live_port_free(args.live_host, args.live)
        live_available()
        live = (args.live_host, args.live)
    try:
        res = launch(
            cfg,
            Path(args.out),
            connect=args.connect,
            listen=args.listen,
            zenoh_config=args.zenoh_config,
            progress=not args.quiet,
            insecure=args.insecure,
            overwrite=args.overwrite,
            deploy=Path(args.deploy) if args.deploy else None,
            strict_realtime=args.strict_realtime,
            live=live,
            agents_per_process=args.agents_per_process,
            hosts=hosts,
            hosts_timeout=args.hosts_timeout,
            router_per_host=args.router_per_host,
        )
    except RuntimeError as exc:  # the embedded router could not listen (EmbeddedRouter, after its attempts)
        if "could not open a Zenoh router" not in str(exc):
            raise
        raise RunFailed(f"run: {exc}") from None
    summary = summarise(args.out) if Path(args.out).exists() else None
    if summary is not None:
        print(format_summary(summary))
    print(f"recording: {res.out}  ({res.wall:.1f} s wall)")
    for line in outage_lines(res.outages, cfg.run.Ts):  # last, so a run that went through an outage ends saying so
        print(line)
    if not res.completed:
        print(f"rdlmpc: run did not complete: {res.reason}", file=sys.stderr)
        return res.exit_code  # 1, or 128 + the signal that stopped it (130: Ctrl-C)
    return control_exit(summary.verdict if summary else None, cfg.run.on_control_failure)


def _hosts(args: argparse.Namespace, cfg):
    """``--hosts FILE`` and ``--host NAME=LINKS``: the hosts of the run, checked against ``cfg`` (None: none)."""
    from .placement import check_placement, parse_host_options, read_hosts_file

    if not args.hosts and not args.host:
        return None
    if args.hosts_timeout <= 0:
        raise ConfigError(f"--hosts-timeout: expected seconds > 0, got {args.hosts_timeout:g}")
    hosts = read_hosts_file(Path(args.hosts)) if args.hosts else {}
    for name, spec in parse_host_options(args.host or []).items():
        if name in hosts:
            raise ConfigError(f"--host {name}: already in {args.hosts}")
        hosts[name] = spec
    check_placement(cfg, hosts)
    return hosts


def replay_command(args: argparse.Namespace) -> int:
    """``rdlmpc replay``: every argument checked before the file is read, then the summary and
    what was asked for (figures, export, republishing), and last the recorded run's control verdict and the
    file's own verdict (intact, truncated: exit 7, damaged: exit 8; the largest code wins)."""
    from .delivery import replay_exit
    from .outages import outage_lines
    from .replay import summarise
    from .replay_plot import plot
    from .summary_text import format_summary

    recording(args.file)
    if args.plot:
        output_dir(args.plot, "--plot")
    if args.export:
        if args.export[0] == "parquet":  # before the directory is made: nothing is done without it
            from .export import parquet_module

            try:
                parquet_module()
            except ImportError as exc:
                raise ConfigError(str(exc)) from None
        output_dir(args.export[1], "--export")
    if args.republish:
        if args.speed < 0:
            raise ConfigError(f"--speed: must be >= 0, got {args.speed:g}")
        zenoh_config_file(args.zenoh_config)
        endpoints([args.connect] if args.connect else None, "--connect")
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
    # last, as `rdlmpc run` ends: a run that went through an outage ends saying so
    for line in outage_lines(summary.outages, summary.config.run.Ts, since="the recording began"):
        print(line)
    return replay_exit(summary, args.file)


def compare_command(args: argparse.Namespace) -> int:
    """``rdlmpc compare``: Table 1 and the figures, the scaling table, or the robustness table."""
    from .compare import Interrupted

    try:
        return stress_command(args, config_from_args, output_dir) if args.stress is not None else _compare_runs(args)
    except Interrupted as exc:
        # a second Ctrl-C is not needed, and nothing is reported from a comparison cut short
        raise RunFailed(
            f"compare: {exc}; the finished runs are in {args.out}/ (--reuse reads them instead of running them again)"
        ) from None


def _compare_runs(args: argparse.Namespace) -> int:
    from .compare import compare_exit, run_all, table1, write_results

    cfg = config_from_args(args)
    if args.seeds < 1:
        raise ConfigError(f"--seeds: need at least 1, got {args.seeds}")
    if args.scale and any(n < 1 for n in args.sizes):
        raise ConfigError(f"--sizes: every N must be >= 1, got {args.sizes}")
    out = output_dir(args.out, "--out")
    seeds = list(range(args.seeds))
    if args.scale:
        from .compare import run_scale, scale_table

        srows = run_scale(cfg, args.sizes, out, tuple(args.methods), progress=not args.quiet)
        text = scale_table(srows)
        (out / "scale.md").write_text(text + "\n")
        print(text)
        return 0
    if args.robustness:
        from ..plant.uncertainty import UNCERTAINTY_KINDS
        from .compare import robustness_table

        fams = {}
        for kind in UNCERTAINTY_KINDS:
            # constant at each agent's last vertex (the chain's alpha = 1), switching at every sample:
            # the hard cases of each family
            fam = {
                "kind": kind,
                "hold": 1 if kind == "switching" else cfg.uncertainty.hold,
                "vertex": -1 if kind == "constant" else None,
                "weights": None,
            }
            fcfg = cfg.replace(uncertainty=fam)
            fams[kind] = run_all(
                fcfg, seeds, out / kind, (Method.RD_LMPC, Method.C_MPC), progress=not args.quiet, reuse=args.reuse
            )
        text = robustness_table(fams, float(cfg.system_spec.u_max_vector().max()))
        (out / "robustness.md").write_text(text + "\n")
        print(text)
        return compare_exit([r for rs in fams.values() for r in rs], cfg.run.on_control_failure)
    rows = run_all(cfg, seeds, out, tuple(args.methods), progress=not args.quiet, reuse=args.reuse)
    print(table1(rows))
    print(f"wrote {write_results(rows, cfg, seeds, out, tuple(args.format))}")
    return compare_exit(rows, cfg.run.on_control_failure)


def simulate_command(args: argparse.Namespace) -> int:
    """``rdlmpc simulate``: the reference loop in one process (launch/outcome.py)."""
    from .outcome import simulate_command as simulate

    return simulate(config_from_args(args))


def config_command(args: argparse.Namespace) -> int:
    """``rdlmpc config show|schema|layout``."""
    import json

    from ..protocol import configref

    if args.config_cmd in ("schema", "layout"):
        if args.config_cmd == "layout":
            from .foxglove import layout

            text = json.dumps(layout(config_from_args(args).system_spec), indent=1) + "\n"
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
    cfg = config_from_args(args)
    print(configref.to_toml(cfg) if args.toml else configref.format_reference(configref.reference(cfg)))
    return 0


def router_command(args: argparse.Namespace) -> int:
    """``rdlmpc router``: listen until SIGINT/SIGTERM; a busy port is one line, not a Zenoh error."""
    from ..protocol.signals import shutdown_signals
    from ..protocol.zenohcfg import EmbeddedRouter

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port: expected 0..65535, got {args.port}")
    zenoh_config_file(args.zenoh_config)
    endpoints(args.listen, "--listen")
    endpoints([args.connect] if args.connect else None, "--connect")
    where = f"{args.host}:{args.port}"
    if args.connect and not args.listen:
        raise ConfigError("--connect: give --listen too (a host's router: --listen unixsock-stream/PATH)")
    if args.listen:
        connect = [args.connect] if args.connect else None
        session, endpoint = open_router(args.listen, args.zenoh_config, connect), ", ".join(args.listen)
    else:
        try:
            router = EmbeddedRouter(args.port or None, host=args.host, zenoh_config_file=args.zenoh_config).open()
        except Exception as exc:  # zenoh.ZError, or EmbeddedRouter's RuntimeError after its attempts
            text = str(exc)
            if "Address already in use" in text:
                raise RunFailed(
                    f"router: {where} is already in use (another rdlmpc router, zenohd or rmw_zenoh's "
                    "router listens there); choose another --port, or --port 0 for a free one"
                ) from None
            raise RunFailed(f"router: could not listen on {where}: {one_line(text)}") from None
        session, endpoint = router.session, router.endpoint
    with shutdown_signals(raise_on_repeat=False) as stop:
        try:
            print(f"router listening on {endpoint}", flush=True)
            while not stop.wait(ROUTER_POLL):
                pass
        finally:
            session.close()
    return 0


#: Each user command's handler, by its name; any other command is a node (:mod:`~rdlmpc.launch.node_cmd`).
def change_command(args: argparse.Namespace) -> int:
    """``rdlmpc join`` / ``rdlmpc leave``: the plant's decision in one line; exit 0 applied, 2 refused."""
    from .replug_request import request_change
    from .replug_socket import ask_launcher

    x0 = getattr(args, "x0", None)
    if args.connect is None:  # the run's own launcher, on its socket
        a = ask_launcher(args.run, args.cmd, args.agent, x0)
        accepted, k, reason = a["accepted"], a["k"], a["reason"]
    else:
        d = request_change(args.run, args.connect, args.cmd, args.agent, x0, zenoh_config=args.zenoh_config)
        accepted, k, reason = d.accepted, d.k, d.reason
    print(f"{args.cmd} of {args.agent!r} at tick {k}: {'applied' if accepted else 'refused'}: {reason}")
    return 0 if accepted else 2


COMMANDS = {
    "join": change_command,
    "leave": change_command,
    "run": run_command,
    "compare": compare_command,
    "simulate": simulate_command,
    "replay": replay_command,
    "config": config_command,
    "deploy": deploy_command,
    "router": router_command,
    "views": lambda args: views_command(args, recording),
    "host": lambda args: _host_daemon(args),
}


def _host_daemon(args: argparse.Namespace) -> int:
    from .hostd import host_command

    return host_command(args)
