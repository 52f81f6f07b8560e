"""One ``rdlmpc run --hosts`` command over two machines: two network namespaces joined by a veth pair.

Run (as root, with iproute2)::

    python benchmarks/netns_hosts.py --agents 8 --duration 2                     # lockstep, N = 8 split 4 + 4
    python benchmarks/netns_hosts.py --agents 8 --duration 20 --mode realtime
    python benchmarks/netns_hosts.py --agents 4 --duration 6 --cut 1             # B's cable down 2 s, 1 s in
    python benchmarks/netns_hosts.py --agents 4 --duration 4 --kill-host 1       # B's daemon SIGKILLed, restarted
    python benchmarks/netns_hosts.py --agents 8 --duration 2 --router            # the router a process of its own
    python benchmarks/netns_hosts.py --agents 8 --duration 20 --mode realtime --router-per-host   # B's own router

Machine A (``<net>.1``) runs the one command ``rdlmpc run --hosts ... --listen tls/<A>:7447 --deploy DIR`` with the
files of ``rdlmpc deploy --tls --host b=...``, which opens the deployment's router in the launcher (``--router``:
``rdlmpc router`` in a process of its own, and ``run --connect``); machine B (``<net>.2``) runs ``rdlmpc host --name
b`` with its own file only and the upper half of the links. ``--cut S``: S seconds after every node is ready, B's
end of the cable is down for ``CUT_S``. ``--kill-host S``: S seconds after, B's daemon is SIGKILLed and started
again. Prints the launcher's output (its outage lines and the summary) and, in lockstep without a fault, whether the
recording equals the reference loop bit for bit.
The namespaces are those of ``tests/test_hosts_netns.py`` (``tests/_netns.py``), removed at the end.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from _netns import Procs, free_subnet, ip, unavailable, veth_pair  # noqa: E402

from rdlmpc.launch.deploy import write_deployment  # noqa: E402

#: How long the cable is down with ``--cut`` [s].
CUT_S = 2.0
PORT = 7447
RUN_WAIT_S = 1800
#: The ticks reported apart as the start-up (the misses of a start-up transient fall there).
START_TICKS = 3


def misses_by_tick(path: Path) -> str:
    """Where the deadline misses fell: the start-up ticks 0..START_TICKS-1 against the rest (one line)."""
    from rdlmpc.launch.recording import load

    rec = load(path)
    per_tick = np.diff(np.concatenate([[0], rec.deadline_misses]))
    early = per_tick[:START_TICKS]
    return (
        f"deadline misses: {int(per_tick.sum())}, at ticks 0..{START_TICKS - 1}: {early.tolist()}, "
        f"after: {int(per_tick[START_TICKS:].sum())}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=8)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--cut", type=float, metavar="S")
    ap.add_argument("--kill-host", type=float, metavar="S")
    ap.add_argument("--router", action="store_true", help="rdlmpc router apart, and run --connect")
    ap.add_argument("--router-per-host", action="store_true", help="run --router-per-host: B's agents on B's router")
    ap.add_argument("--out", default="runs/netns-hosts")
    args = ap.parse_args()
    tag = f"{os.getpid() % 100000}"
    reason = unavailable(tag)
    net = free_subnet() if reason is None else None
    if reason or net is None:
        print(f"netns_hosts: {reason or 'no free 10.213.N.0/24 subnet'}", file=sys.stderr)
        return 1
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    upper = list(range(args.agents // 2, args.agents))
    with veth_pair(tag, net) as ((a, b), (addr, _)):
        d = out / "deploy"
        write_deployment(d, args.agents, False, tls=True, addresses=(addr,), hosts=[f"b={','.join(map(str, upper))}"])
        ep = f"tls/{addr}:{PORT}"
        in_a, in_b = ("ip", "netns", "exec", a), ("ip", "netns", "exec", b)
        procs = Procs(out, print_logs=False)
        host = ["host", "--name", "b", "--connect", ep, "--zenoh-config", str(d / "hosts" / "b" / "host-b.json5")]
        try:
            if args.router:
                procs.start("router", "router", "--listen", ep, "--zenoh-config", str(d / "router.json5"), prefix=in_a)
                procs.wait_line("router", "router listening on", 30)
            procs.start("host-b", *host, prefix=in_b)  # it tries again until the router is up
            cmd = [
                "run",
                "--preset",
                "paper",
                "--agents",
                str(args.agents),
                "--duration",
                str(args.duration),
                "--mode",
                args.mode,
                "--connect" if args.router else "--listen",
                ep,
                "--deploy",
                str(d),
                "--host",
                f"b={upper[0]}-{upper[-1]}",
                "--out",
                str(out / "run.mcap"),
                "--overwrite",
                *(["--router-per-host"] if args.router_per_host else []),
            ]
            print("rdlmpc " + " ".join(cmd), flush=True)
            t0 = time.monotonic()
            run = procs.start("run", *cmd, prefix=in_a)
            if args.cut is not None or args.kill_host is not None:
                procs.wait_line("run", "nodes ready", RUN_WAIT_S)
                time.sleep(args.cut if args.cut is not None else args.kill_host)
                if args.cut is not None:
                    ip("netns", "exec", b, "ip", "link", "set", f"rdv{tag}b", "down")
                    print(f"B's cable down at {time.strftime('%H:%M:%S')} for {CUT_S:g} s", flush=True)
                    time.sleep(CUT_S)
                    ip("netns", "exec", b, "ip", "link", "set", f"rdv{tag}b", "up")
                else:
                    procs.p["host-b"].send_signal(signal.SIGKILL)
                    procs.p["host-b"].wait(timeout=30)
                    print(f"B's daemon SIGKILLed at {time.strftime('%H:%M:%S')}; started again", flush=True)
                    procs.start("host-b-again", *host, prefix=in_b)
            rc = run.wait(timeout=RUN_WAIT_S)
            print(f"exit {rc} in {time.monotonic() - t0:.1f} s", flush=True)
            print(
                "\n".join(
                    line for line in procs.log("run").replace("\r", "\n").splitlines() if not line.startswith("tick ")
                )
            )
        finally:
            procs.close()
    print(misses_by_tick(out / "run.mcap"))
    if args.mode == "lockstep" and args.cut is None and args.kill_host is None:
        from _fault_helpers import assert_matches_reference

        assert_matches_reference(out / "run.mcap", tol=0.0)
        print("the recording equals the in-process reference loop bit for bit")
    return 0


if __name__ == "__main__":
    sys.exit(main())
