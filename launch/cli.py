"""The ``rdlmpc`` command: ``run`` (the main job), each node alone, ``replay`` and ``simulate``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..plant.system import ConfigError
from ..protocol.config import METHODS, MODES, RunConfig, load, preset


def _config(args: argparse.Namespace) -> RunConfig:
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

        with open(path) as f:
            return from_dict(json.load(f))
    return load(path)


def _node_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the run's config (TOML, or the launcher's config.json)")
    p.add_argument("--run", required=True, help="run id (the Zenoh namespace)")
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config file to start from (TLS, access control)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rdlmpc", description="Robust distributed Lasso-MPC over Zenoh")
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="a real multi-process run over Zenoh, recorded to MCAP")
    r.add_argument("--config", help="TOML config file")
    r.add_argument("--preset", default=None, help="named preset (default: paper)")
    r.add_argument("--method", choices=METHODS)
    r.add_argument("--agents", type=int, help="number of agents N (scales the preset's generator)")
    r.add_argument("--duration", type=float, help="simulated seconds")
    r.add_argument("--mode", choices=MODES)
    r.add_argument("--seed", type=int)
    r.add_argument("--out", default="runs/run.mcap", help="MCAP file to write (default runs/run.mcap)")
    r.add_argument("--connect", help="use this Zenoh router instead of the embedded one")
    r.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, access control)")
    r.add_argument("--deploy", metavar="DIR",
                   help="with --connect: the folder `rdlmpc deploy` wrote; each node logs in with its own "
                        "DIR/<node>.json5")
    r.add_argument("--insecure", action="store_true",
                   help="no authentication or access control on the embedded router (anybody who reaches it can "
                        "steer the run); default: per-run credentials and an ACL")
    r.add_argument("--quiet", action="store_true")

    s = sub.add_parser("simulate", help="the in-process reference loop (no network)")
    s.add_argument("--config")
    s.add_argument("--preset", default=None)
    s.add_argument("--method", choices=METHODS)
    s.add_argument("--agents", type=int)
    s.add_argument("--duration", type=float)
    s.add_argument("--seed", type=int)

    for role, text in (("agent", "one link's agent"), ("plant", "the plant"), ("central", "the C-MPC controller"),
                       ("record", "the MCAP recorder")):
        p = sub.add_parser(role, help=f"run {text} alone against a router")
        _node_common(p)
        if role == "agent":
            p.add_argument("--link", type=int, required=True)
        if role == "record":
            p.add_argument("--out", required=True)
        if role == "plant":
            p.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder")

    c = sub.add_parser("compare", help="all four methods through the real runtime: Table 1, Figs 2-5, results.md")
    c.add_argument("--config")
    c.add_argument("--preset", default=None)
    c.add_argument("--seeds", type=int, default=5, help="seeds 0..M-1 (default 5)")
    c.add_argument("--duration", type=float)
    c.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    c.add_argument("--out", default="runs/compare", help="output directory (default runs/compare)")
    c.add_argument("--reuse", action="store_true",
                   help="read recordings of the same config already in OUT/runs instead of running them again")
    c.add_argument("--robustness", action="store_true",
                   help="RD-LMPC and C-MPC over every alpha(t) family: bound, certificates, fallbacks")
    c.add_argument("--scale", action="store_true", help="the scale study: N = 3, 6, 12, 24, 48")
    c.add_argument("--sizes", type=int, nargs="+", default=[3, 6, 12, 24, 48], help="N for --scale")
    c.add_argument("--quiet", action="store_true")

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

    rp = sub.add_parser("replay", help="summarise (and plot) a recorded run")
    rp.add_argument("file")
    rp.add_argument("--plot", metavar="DIR", help="write PNG figures of states and inputs per subsystem")
    rp.add_argument("--republish", action="store_true", help="put the recorded messages back on Zenoh")
    rp.add_argument("--speed", type=float, default=1.0, help="time scale of --republish (0: as fast as possible)")
    rp.add_argument("--connect", help="router for --republish (default: an embedded one)")
    rp.add_argument("--zenoh-config", help="Zenoh JSON5 config file for --republish")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return _dispatch(args)
    except ConfigError as exc:
        print(f"rdlmpc: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"rdlmpc: error: no such file: {exc.filename}", file=sys.stderr)
        return 2
    except Exception as exc:  # a refused or unreachable router is a one-line error, not a traceback
        if type(exc).__name__ == "ZError":
            print(f"rdlmpc: error: zenoh: {exc}", file=sys.stderr)
            return 3
        raise
    except KeyboardInterrupt:
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    if args.cmd == "run":
        from .replay import format_summary, summarise
        from .run import launch

        cfg = _config(args)
        res = launch(cfg, Path(args.out), connect=args.connect, zenoh_config=args.zenoh_config,
                     progress=not args.quiet, insecure=args.insecure,
                     deploy=Path(args.deploy) if args.deploy else None)
        if Path(args.out).exists():
            print(format_summary(summarise(args.out)))
        print(f"recording: {res.out}  ({res.wall:.1f} s wall)")
        if not res.completed:
            print(f"rdlmpc: run did not complete: {res.reason}", file=sys.stderr)
            return 1
        return 0
    if args.cmd == "compare":
        from .compare import run_all, table1, write_results

        cfg = _config(args)
        out = Path(args.out)
        seeds = list(range(args.seeds))
        if args.seeds < 1:
            raise ConfigError(f"--seeds: need at least 1, got {args.seeds}")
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
                fams[kind] = run_all(fcfg, seeds, out / kind, ("rd-lmpc", "c-mpc"), progress=not args.quiet,
                                     reuse=args.reuse)
            text = robustness_table(fams, float(cfg.system_spec.u_max_vector().max()))
            (out / "robustness.md").write_text(text + "\n")
            print(text)
            return 0 if all(r.completed for rs in fams.values() for r in rs) else 1
        rows = run_all(cfg, seeds, out, tuple(args.methods), progress=not args.quiet, reuse=args.reuse)
        print(table1(rows))
        print(f"wrote {write_results(rows, cfg, seeds, out)}")
        return 0 if all(r.completed for r in rows) else 1
    if args.cmd == "simulate":
        from ..agents.reference import simulate

        cfg = _config(args)
        t0 = time.perf_counter()
        tr = simulate(cfg.scenario, cfg.run.method, cfg.method_params)
        print(f"{cfg.run.method}: cost {tr.cost():.6f} over {cfg.scenario.n_ticks} ticks, "
              f"max|u| {abs(tr.u).max():.3f}, {time.perf_counter() - t0:.1f} s")
        return 0
    if args.cmd == "replay":
        from .replay import format_summary, plot, summarise

        print(format_summary(summarise(args.file)))
        if args.plot:
            for f in plot(args.file, args.plot):
                print(f"wrote {f}")
        if args.republish:
            from .replay import republish

            n = republish(args.file, args.connect, speed=args.speed, zenoh_config=args.zenoh_config)
            print(f"republished {n} samples")
        return 0
    if args.cmd == "deploy":
        from .security import deployment_files

        cfg = _config(args)
        files = deployment_files(Path(args.out), cfg.n_agents, cfg.run.method == "c-mpc")
        for f in files:
            print(f"wrote {f}")
        print(f"start the router with: rdlmpc router --host <address> --zenoh-config {Path(args.out) / 'router.json5'}; "
              f"then: rdlmpc run --connect tcp/<address>:<port> --deploy {args.out} (or give each node its own "
              "<node>.json5 with --zenoh-config)")
        return 0
    if args.cmd == "router":
        from .supervisor import shutdown_signals
        from .zenohcfg import EmbeddedRouter

        if args.listen:
            import zenoh

            from .zenohcfg import router_config

            with shutdown_signals(raise_on_repeat=False) as stop, \
                    zenoh.open(router_config(args.listen, zenoh_config_file=args.zenoh_config)):
                print(f"router listening on {', '.join(args.listen)}", flush=True)
                while not stop.wait(0.5):
                    pass
            return 0
        with shutdown_signals(raise_on_repeat=False) as stop, \
                EmbeddedRouter(args.port or None, host=args.host, zenoh_config_file=args.zenoh_config) as router:
            print(f"router listening on {router.endpoint}", flush=True)
            while not stop.wait(0.5):
                pass
        return 0
    # A node alone.
    from .transport import setup_logging

    _die_with_launcher()

    cfg = _load_any(args.config)
    connect = [args.connect]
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
    raise AssertionError(args.cmd)


if __name__ == "__main__":
    sys.exit(main())
