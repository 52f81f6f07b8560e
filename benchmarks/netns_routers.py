"""What a router per machine adds: two machines (network namespaces on one veth pair), one router against two.

Run (as root, with iproute2)::

    python benchmarks/netns_routers.py --agents 32 --duration 5 --repeat 2 [--pin] [--per-process K]

Machine A (namespace ``A``) runs the main router (``rdlmpc router``, the files of ``rdlmpc deploy --host
b=N/2..N-1``), the plant, the recorder and agents 0..N/2-1; machine B (namespace ``B``) agents N/2..N-1. Two
layouts of the same lockstep run (``fast`` preset), alternated ``--repeat`` times (one, per-host, then per-host,
one, ...):

* ``one``: B's agents connect to A's router across the veth (today's ``rdlmpc run --hosts``);
* ``per-host``: B has its own router (``rdlmpc router --listen unixsock-stream/... --connect tcp/<A>:7447
  --zenoh-config hosts/b/router-b.json5``, as ``rdlmpc run --router-per-host`` has B's daemon open it), B's agents
  connect to it over a Unix socket, and only the router-to-router link crosses the veth.

``--pin``: every process of A on CPU 0 and every process of B on CPU 1 (``taskset``), two 1-core machines; without
it both namespaces share both cores, one 2-core machine whose network is a veth. ``--per-process K``: K agents to a
process (``rdlmpc agents --links``), to fit large N in memory.

Printed per layout, median over the repeats: the tick latency (median and p99 of the plant's ``tick_wall``), the CPU
per tick of each machine (the sum over its processes of ``utime + stime``) and of each router apart, and what
crossed the veth per tick (packets and kB each way, A's end's counters, ``/proc/<pid>/net/dev`` of a process in A),
all over the ticking window (first measurement to last plant stats, the recording's receipt times). The benchmark
process itself reaches A's router over a second listening endpoint, a Unix socket, as the monitor user (the
recorder's readiness). Exits with one line if a namespace cannot be made.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent / "tests")]
from _netns import Procs, veth_pair  # noqa: E402
from netns_split import (  # noqa: E402
    NODE_EXIT_S,
    PLANT_WAIT_S,
    RECORDER_READY_S,
    Sampler,
    cpu_per_tick,
    print_medians,
    tag_and_net,
)

from rdlmpc.launch.deploy import write_deployment  # noqa: E402
from rdlmpc.launch.plan import node_env  # noqa: E402
from rdlmpc.protocol.cachedir import cache_dir  # noqa: E402
from rdlmpc.protocol.config import preset  # noqa: E402
from rdlmpc.protocol.keys import alive_all  # noqa: E402
from rdlmpc.protocol.problemcache import DiskProblemCache, precompile  # noqa: E402
from rdlmpc.protocol.zenohcfg import LivelinessWatcher, client_config  # noqa: E402

PORT = 7447  # the namespaces are new: nothing else listens in them
ROUTER_WAIT_S = 60.0
LAYOUTS = ("one", "per-host")
NET_FIELDS = ("rx_bytes", "rx_packets", "tx_bytes", "tx_packets")


def net_dev(pid: int, dev: str) -> dict[str, int] | None:
    """``dev``'s counters in the network namespace of ``pid`` (``/proc/<pid>/net/dev``), None if gone."""
    try:
        with open(f"/proc/{pid}/net/dev") as f:
            for line in f:
                name, sep, rest = line.partition(":")
                if sep and name.strip() == dev:
                    v = rest.split()
                    return {
                        "rx_bytes": int(v[0]),
                        "rx_packets": int(v[1]),
                        "tx_bytes": int(v[8]),
                        "tx_packets": int(v[9]),
                    }
    except OSError:
        return None
    return None


class NetSampler(Sampler):
    """:class:`netns_split.Sampler` (CPU per process, its namespace), with the veth's counters at each snapshot."""

    def __init__(self, run: str, pids: dict[str, int], watch: int, dev: str) -> None:
        super().__init__(run, pids)
        self.watch, self.dev = watch, dev
        self.net: list[tuple[int, dict[str, int]]] = []

    def _snap(self):  # type: ignore[override]
        t, cpu = super()._snap()
        counters = net_dev(self.watch, self.dev)
        if counters is not None:
            self.net.append((t, counters))
        return t, cpu

    def net_window(self, start_ns: int, end_ns: int) -> dict[str, int]:
        inside = [c for t, c in self.net if start_ns <= t <= end_ns]
        return {k: inside[-1][k] - inside[0][k] for k in NET_FIELDS} if len(inside) >= 2 else {}


def one_run(layout: str, n: int, k: int, work: Path, deploy: Path, conf: Path, ns: dict, env: dict, index: int) -> dict:
    """One lockstep run in ``layout``; its latency, CPU per tick by machine and router, veth traffic per tick."""
    run_dir = work / f"run{index}-{layout}"
    run_dir.mkdir()
    out = run_dir / "run.mcap"
    run = f"nsr{os.getpid()}x{index}"
    main, b_dir = deploy / "hosts" / "main", deploy / "hosts" / "b"
    sock_a, sock_b = run_dir / "a.sock", run_dir / "b.sock"
    endpoint = f"tcp/{ns['addr'][0]}:{PORT}"
    procs = Procs(run_dir, print_logs=False)
    group: dict[str, str] = {}
    ok = False
    try:

        def router(side: str, *args: str, conf: Path) -> None:
            procs.start(f"router {side}", "router", *args, "--zenoh-config", str(conf), prefix=ns[side])
            procs.wait_line(f"router {side}", "router listening on", timeout=ROUTER_WAIT_S)
            group[f"router {side}"] = side

        router("A", "--listen", endpoint, "--listen", f"unixsock-stream/{sock_a}", conf=deploy / "router.json5")
        b_connect = endpoint
        if layout == "per-host":
            router("B", "--listen", f"unixsock-stream/{sock_b}", "--connect", endpoint, conf=b_dir / "router-b.json5")
            b_connect = f"unixsock-stream/{sock_b}"
        common = ["--config", str(conf), "--run", run]

        def on_a(name: str, *args: str) -> None:
            node = "recorder" if name == "record" else name
            procs.start(
                node,
                name,
                *common,
                *args,
                "--connect",
                endpoint,
                "--zenoh-config",
                str(main / f"{node}.json5"),
                prefix=ns["A"],
                env=env,
            )
            group[node] = "A"

        on_a("record", "--out", str(out))
        # as `rdlmpc run` does: the others only once the recorder's token is up (the session closed before the next
        # fork: a fork with one open hangs); this process is in neither namespace: A's router's socket
        with (
            zenoh.open(client_config([f"unixsock-stream/{sock_a}"], zenoh_config_file=main / "monitor.json5")) as s,
            LivelinessWatcher(s, alive_all(run)) as alive,
        ):
            alive.wait_for({"recorder"}, timeout=RECORDER_READY_S)
        for side, links in (("A", range(n // 2)), ("B", range(n // 2, n))):
            folder, connect = (main, endpoint) if side == "A" else (b_dir, b_connect)
            links = list(links)
            for j in range(0, len(links), k):
                chunk = links[j : j + k]
                name = f"agents-{chunk[0]}" if k > 1 else f"agent-{chunk[0]}"
                argv = (
                    ("agents", "--links", *map(str, chunk)) if k > 1 else ("agent", "--link", str(chunk[0]))
                ) + tuple(common)
                files = [str(folder / f"agent-{i}.json5") for i in chunk]
                procs.start(name, *argv, "--connect", connect, "--zenoh-config", *files, prefix=ns[side], env=env)
                group[name] = side
        on_a("plant")
        pids = {name: p.pid for name, p in procs.p.items()}
        with NetSampler(run, pids, pids["router A"], ns["dev"]) as sampler:
            rc = procs.p["plant"].wait(timeout=PLANT_WAIT_S)
            for name, p in procs.p.items():
                if not name.startswith("router"):
                    p.wait(timeout=NODE_EXIT_S)
        failed = [(name, p.returncode) for name, p in procs.p.items() if not name.startswith("router") and p.returncode]
        if rc != 0 or failed:
            raise RuntimeError(f"{layout} run {index}: exit codes {failed}; logs in {run_dir}")
        for name, side in group.items():  # where each process really ran
            if sampler.netns.get(name) != ns["inode"][side]:
                raise RuntimeError(f"{name} ran in netns inode {sampler.netns.get(name)}, not {side}'s")
        ok = True
    finally:
        procs.close()
        if not ok:
            for name in ("router A", "router B", "plant", "recorder"):
                print(f"--- {name}.log\n{procs.log(name)[-2000:]}", file=sys.stderr)
    s, per_tick, (start, end, wall), ticks_in = cpu_per_tick(out, sampler)
    net = sampler.net_window(start, end)
    n_ticks = wall / ticks_in if ticks_in > 0 else float("nan")
    tw = np.array(s.tick_walls) * 1e3
    row = {
        "lat_med": float(np.median(tw)),
        "lat_p99": float(np.percentile(tw, 99)),
        "A": sum(v for name, v in per_tick.items() if group[name] == "A"),
        "B": sum(v for name, v in per_tick.items() if group[name] == "B"),
        "router A": per_tick.get("router A", float("nan")),
        "router B": per_tick.get("router B", 0.0),
        "pk A>B": net.get("tx_packets", float("nan")) / n_ticks,
        "pk B>A": net.get("rx_packets", float("nan")) / n_ticks,
        "kB A>B": net.get("tx_bytes", float("nan")) / n_ticks / 1e3,
        "kB B>A": net.get("rx_bytes", float("nan")) / n_ticks / 1e3,
        "missing": sum(s.missing.values()),
        "missing by type": ", ".join(f"{t} {c}" for t, c in s.missing.items() if c) or "none",
        "lost": s.lost_messages,
        "ticks": s.ticks,
    }
    return row


COLUMNS = ("lat_med", "lat_p99", "A", "B", "router A", "router B", "pk A>B", "pk B>A", "kB A>B", "kB B>A")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=32, help="N, split N/2 and N/2 over machines A and B")
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run [s]")
    ap.add_argument("--repeat", type=int, default=2, metavar="R", help="runs of each layout, alternated")
    ap.add_argument("--per-process", type=int, default=1, metavar="K", help="K agents to a process (default 1)")
    ap.add_argument("--pin", action="store_true", help="A's processes on CPU 0, B's on CPU 1 (two 1-core machines)")
    ap.add_argument("--keep", metavar="DIR", help="keep the recordings and logs under DIR")
    args = ap.parse_args()
    if args.agents < 2 or args.agents % 2:
        ap.error(f"--agents: expected an even N >= 2, got {args.agents}")
    if args.repeat < 1 or args.per_process < 1:
        ap.error("--repeat and --per-process: expected at least 1")
    if args.pin and (os.cpu_count() or 1) < 2:
        ap.error("--pin: needs 2 CPUs")
    made = tag_and_net("netns_routers")
    if made is None:
        return 2
    tag, net = made
    n = args.agents
    cfg = preset("fast").replace(run={"duration": args.duration, "mode": "lockstep"}, chain={"n_links": n})
    load0 = os.getloadavg()
    rows: list[tuple[str, dict]] = []
    with tempfile.TemporaryDirectory(prefix="netns_routers-") as tmp:
        work = Path(args.keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        conf = work / "config.json"
        conf.write_text(json.dumps(cfg.to_dict()))
        deploy = work / "deploy"
        write_deployment(deploy, n, False, hosts=[f"b={','.join(map(str, range(n // 2, n)))}"])
        precompile(cfg, DiskProblemCache(cache_dir()))  # as `rdlmpc run` does: the agents only load the problems
        env = {**os.environ, **node_env()}
        with veth_pair(tag, net) as ((a, b), addr):
            pin = {"A": ("taskset", "-c", "0"), "B": ("taskset", "-c", "1")} if args.pin else {"A": (), "B": ()}
            ns = {
                "A": ("ip", "netns", "exec", a, *pin["A"]),
                "B": ("ip", "netns", "exec", b, *pin["B"]),
                "addr": addr,
                "dev": f"rdv{tag}a",
                "inode": {side: os.stat(f"/run/netns/{name}").st_ino for side, name in (("A", a), ("B", b))},
            }
            layouts = [lay for r in range(args.repeat) for lay in (LAYOUTS, LAYOUTS[::-1])[r % 2]]
            for i, layout in enumerate(layouts):
                t0 = time.monotonic()
                row = one_run(layout, n, args.per_process, work, deploy, conf, ns, env, i)
                rows.append((layout, row))
                print(
                    f"  run {i} {layout:8s}: {row['ticks']} ticks, latency median {row['lat_med']:.1f} ms, CPU/tick A "
                    f"{row['A']:.1f} B {row['B']:.1f} ms, veth {row['pk A>B']:.0f}+{row['pk B>A']:.0f} packets/tick, "
                    f"missing {row['missing by type']}, {time.monotonic() - t0:.0f} s, load {os.getloadavg()[0]:.1f}",
                    flush=True,
                )
    print("cleanup: both namespaces (and their veth pair) are removed (checked)")
    load1 = os.getloadavg()
    print(
        f"\nfast preset, lockstep, N = {n} ({n // 2} per machine), {args.duration:g} s simulated, {args.repeat} runs "
        f"per layout alternated, {args.per_process} agent(s) per process, "
        f"{'pinned: A on CPU 0, B on CPU 1' if args.pin else 'unpinned'}; {os.cpu_count()} cores; load average "
        f"(1 min) {load0[0]:.1f} at start, {load1[0]:.1f} at end"
    )
    print("ms per tick (latency, CPU); packets and kB per tick across the veth; median over runs")
    print_medians(rows, LAYOUTS, COLUMNS, COLUMNS, ("missing", "lost"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
