"""``rdlmpc agent|agents|plant|central|record|live``: one node (or one host of agents) alone against a router.

The launcher starts each node this way (:func:`~rdlmpc.launch.plan.node_argv`); a node started by hand
is the same command.
"""

from __future__ import annotations

import argparse
import sys

from .inputs import endpoints, node_config, zenoh_config_file

#: ``prctl`` option: the signal this process gets when its parent dies (Linux).
_PR_SET_PDEATHSIG = 1


def die_with_launcher() -> None:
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


def node_command(args: argparse.Namespace) -> int:
    """A node alone (``agent``, ``agents``, ``central``, ``plant``, ``record``, ``live``)."""
    from ..protocol.transport import setup_logging

    die_with_launcher()

    for path in args.zenoh_config if isinstance(args.zenoh_config, list) else [args.zenoh_config]:
        zenoh_config_file(path)
    endpoints([args.connect], "--connect")
    cfg = node_config(args.config)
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
