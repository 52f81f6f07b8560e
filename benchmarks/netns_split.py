"""What a second machine adds: agents split over two network namespaces, against all on loopback.

Run (as root, with iproute2)::

    python benchmarks/netns_split.py --agents 16 --duration 5 --repeat 2

Two layouts of the same lockstep run (``fast`` preset, N agents), alternated ``--repeat`` times
(netns, loopback, then loopback, netns, ...):

* ``netns``: "host 0" is the root namespace, with the router (``rdlmpc router --host`` on the
  address of a bridge the benchmark creates), the plant and the recorder; agents 0..N/2-1 run in
  namespace "host A", agents N/2..N-1 in "host B" (``ip netns exec``), each namespace reaching the
  bridge through its own veth, so every agent's traffic crosses veth + bridge + TCP to the router;
* ``loopback``: every process in the root namespace, the router on 127.0.0.1.

Both use the router, credentials and access control of ``rdlmpc deploy`` (one node file per node),
the same config and the same problem cache; only where the agents run differs. The namespace
setup is the one of ``tests/test_deployment.py`` (``tests/_netns.py``), created once for the
invocation and removed (and checked gone) at the end, whatever happened.

Printed per layout, median over the repeats: the tick latency (median and p99 of the plant's
``tick_wall`` in the recording, ``rdlmpc replay``'s summary) and the CPU per tick by host, the sum
over that host's processes of ``utime + stime`` from ``/proc/<pid>/stat``, sampled every
``SAMPLE_S`` and taken between the first and the last sample inside the ticking window (first
measurement to last plant stats, the recording's receipt times); the router's share of host 0 is shown apart.
Each process's host is read from its ``/proc/<pid>/ns/net`` while it runs. In the loopback layout
the columns "host A"/"host B" are the same two groups of agents, all in the root namespace.

This machine's cores are shared by every namespace: the split adds no CPU here, so its figures
say what each of two real machines would need, not a speed-up. Exits with one line if a
namespace cannot be made (not root, no ``ip``, not permitted).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent / "tests")]
from _netns import Procs, free_subnet, network_namespaces, start_router, unavailable  # noqa: E402
from runtime import CpuSampler  # noqa: E402

from rdlmpc.launch.plan import node_env  # noqa: E402
from rdlmpc.launch.replay import summarise  # noqa: E402
from rdlmpc.protocol.cachedir import cache_dir  # noqa: E402
from rdlmpc.protocol.config import preset  # noqa: E402
from rdlmpc.protocol.keys import alive_all  # noqa: E402
from rdlmpc.protocol.mcapread import read_run  # noqa: E402
from rdlmpc.protocol.messages import Measurement, PlantStats  # noqa: E402
from rdlmpc.protocol.problemcache import DiskProblemCache, precompile  # noqa: E402
from rdlmpc.protocol.zenohcfg import LivelinessWatcher, client_config  # noqa: E402

# /proc sampling period: fine against a ticking window of a few seconds (50 ticks at the default duration)
SAMPLE_S = 0.05
PLANT_WAIT_S = 600.0  # the whole run, start-up of N agents included, on a loaded 2-core machine
RECORDER_READY_S = 120.0  # its start-up (imports, session), on a loaded machine
NODE_EXIT_S = 60.0  # the others after the plant finished (the recorder drains and closes its file)
HOSTS = ("host 0", "host A", "host B")
_CLK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` [s] (all its threads), ``None`` if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLK
    except (OSError, IndexError, ValueError):
        return None


def _netns_inode(path: str) -> int | None:
    """The network namespace inode of ``/proc/<pid>/ns/net`` or ``/run/netns/<name>``."""
    try:
        return os.stat(path).st_ino
    except OSError:
        return None


class Sampler(CpuSampler):
    """:class:`runtime.CpuSampler`'s thread, every ``SAMPLE_S``: the CPU of each named process (all
    its threads, wall clock ns), and the network namespace each runs in."""

    def __init__(self, run: str, pids: dict[str, int]) -> None:
        super().__init__(run, period=SAMPLE_S)
        self.pids = pids
        self.netns: dict[str, int] = {}

    def _snap(self) -> tuple[int, dict[str, float]]:  # type: ignore[override]
        t = time.time_ns()
        cpu = {}
        for name, pid in self.pids.items():
            c = _cpu_s(pid)
            if c is not None:
                cpu[name] = c
                ino = _netns_inode(f"/proc/{pid}/ns/net")  # read while it runs: `ip netns exec` has switched
                if ino is not None:
                    self.netns[name] = ino
        return t, cpu

    def window(self, start_ns: int, end_ns: int) -> tuple[float, dict[str, float]]:
        """Seconds between the first and last snapshot inside ``[start_ns, end_ns]``, and each process's CPU [s]."""
        inside = [s for s in self.snaps if start_ns <= s[0] <= end_ns]
        if len(inside) < 2:
            return 0.0, {}
        (ta, a), (tb, b) = inside[0], inside[-1]
        return (tb - ta) / 1e9, {n: b[n] - a[n] for n in self.pids if n in a and n in b}


def ticking_window(mcap: Path) -> tuple[int, int]:
    """First measurement to last plant stats, the recording's receipt times [ns]."""
    times = [(t, msg) for _, t, msg in read_run(str(mcap)).messages if isinstance(msg, (Measurement, PlantStats))]
    first = min(t for t, m in times if isinstance(m, Measurement))
    last = max(t for t, m in times if isinstance(m, PlantStats))
    return first, last


def tag_and_net(prog: str) -> tuple[str, str] | None:
    """A tag for this invocation's namespaces and a free subnet for them, or None after one line saying why not."""
    tag = f"{os.getpid() % 100000}"
    reason = unavailable(tag)
    net = free_subnet() if reason is None else None
    if reason is None and net is None:
        reason = "no free 10.213.N.0/24 subnet"
    if reason is not None:
        print(f"{prog}: cannot create a network namespace: {reason}", file=sys.stderr)
        return None
    return tag, net


def cpu_per_tick(out: Path, sampler: Sampler):
    """The recording's summary; each process's CPU per tick [ms] over the ticking window; that window (start and
    end [ns], and the seconds between its first and last sample); the mean tick over it [s]."""
    s = summarise(str(out))
    start, end = ticking_window(out)
    wall, cpu = sampler.window(start, end)
    tick_s = (end - start) / 1e9 / max(s.ticks, 1)
    per_tick = {name: c / wall * tick_s * 1e3 for name, c in cpu.items()} if wall > 0 else {}
    return s, per_tick, (start, end, wall), tick_s


def one_run(
    layout: str,
    n: int,
    work: Path,
    deploy: Path,
    conf: Path,
    address: str,
    names: list[str],
    env: dict[str, str],
    index: int,
) -> dict[str, float]:
    """One lockstep run in ``layout``; its latency and CPU per tick by host (ms)."""
    run_dir = work / f"run{index}-{layout}"
    run_dir.mkdir()
    out = run_dir / "run.mcap"
    run = f"nsb{os.getpid()}x{index}"
    host_ns = {"host 0": _netns_inode("/proc/self/ns/net")}
    host_ns.update({h: _netns_inode(f"/run/netns/{ns}") for h, ns in zip(HOSTS[1:], names)})
    procs = Procs(run_dir, print_logs=False)
    ok = False
    try:
        endpoint = start_router(procs, deploy / "router.json5", host=address if layout == "netns" else "127.0.0.1")
        common = ["--config", str(conf), "--run", run, "--connect", endpoint]
        procs.start(
            "recorder", "record", *common, "--out", str(out), "--zenoh-config", str(deploy / "recorder.json5"), env=env
        )
        # As `rdlmpc run` does: the others only once the recorder's token is up, so it records all
        # they publish. The session is closed before the next fork (a fork with one open hangs).
        with (
            zenoh.open(client_config([endpoint], zenoh_config_file=deploy / "monitor.json5")) as session,
            LivelinessWatcher(session, alive_all(run)) as alive,
        ):
            alive.wait_for({"recorder"}, timeout=RECORDER_READY_S)
        group: dict[str, str] = {"router": "host 0", "recorder": "host 0", "plant": "host 0"}
        for i in range(n):
            h = "host A" if i < n // 2 else "host B"
            group[f"agent-{i}"] = h
            prefix = ("ip", "netns", "exec", names[HOSTS.index(h) - 1]) if layout == "netns" else ()
            procs.start(
                f"agent-{i}",
                "agent",
                *common,
                "--link",
                str(i),
                "--zenoh-config",
                str(deploy / f"agent-{i}.json5"),
                prefix=prefix,
                env=env,
            )
        procs.start("plant", "plant", *common, "--zenoh-config", str(deploy / "plant.json5"), env=env)
        with Sampler(run, {name: p.pid for name, p in procs.p.items()}) as sampler:
            rc = procs.p["plant"].wait(timeout=PLANT_WAIT_S)
            for name, p in procs.p.items():
                if name != "router":
                    p.wait(timeout=NODE_EXIT_S)
        failed = [name for name, p in procs.p.items() if name != "router" and p.returncode != 0]
        if rc != 0 or failed:
            raise RuntimeError(
                f"{layout} run {index}: exit codes {[(f, procs.p[f].returncode) for f in failed]}; logs in {run_dir}"
            )
        # Where each process really ran: its namespace, against the layout's plan.
        for name, h in group.items():
            want = host_ns[h] if layout == "netns" else host_ns["host 0"]
            if sampler.netns.get(name) != want:
                raise RuntimeError(f"{name} ran in netns inode {sampler.netns.get(name)}, expected {want} ({h})")
        ok = True
    finally:
        procs.close()
        if not ok:
            for name in ("router", "plant", "recorder", "agent-0"):
                print(f"--- {name}.log\n{procs.log(name)[-2000:]}", file=sys.stderr)
    s, per_tick, (_, _, wall), _ = cpu_per_tick(out, sampler)
    tw = np.array(s.tick_walls) * 1e3
    row = {
        "lat_med": float(np.median(tw)),
        "lat_p99": float(np.percentile(tw, 99)),
        "ticks": s.ticks,
        "window_s": wall,
        "missing": sum(s.missing.values()),
        "misses": s.deadline_misses,
        "lost": s.lost_messages,
        "router": per_tick.get("router", float("nan")),
    }
    for h in HOSTS:
        row[h] = sum(v for name, v in per_tick.items() if group[name] == h) if per_tick else float("nan")
    row["agent"] = (
        float(np.mean([v for name, v in per_tick.items() if name.startswith("agent-")])) if per_tick else float("nan")
    )
    row["all"] = sum(per_tick.values()) if per_tick else float("nan")
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=16, help="N, split N/2 and N/2 over hosts A and B")
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run [s]")
    ap.add_argument("--repeat", type=int, default=2, metavar="K", help="runs of each layout, alternated")
    ap.add_argument(
        "--keep",
        metavar="DIR",
        help="write the recordings and node logs under DIR (kept) instead of a temporary folder",
    )
    args = ap.parse_args()
    if args.agents < 2 or args.agents % 2:
        ap.error(f"--agents: expected an even N >= 2, got {args.agents}")
    if args.repeat < 1:
        ap.error(f"--repeat: expected K >= 1, got {args.repeat}")
    made = tag_and_net("netns_split")
    if made is None:
        return 2
    tag, net = made

    cfg = preset("fast").replace(run={"duration": args.duration, "mode": "lockstep"}, chain={"n_links": args.agents})
    load0 = os.getloadavg()
    rows: list[tuple[str, dict[str, float]]] = []
    with tempfile.TemporaryDirectory(prefix="netns_split-") as tmp:
        work = Path(args.keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        conf = work / "config.json"
        conf.write_text(json.dumps(cfg.to_dict()))
        deploy = work / "deploy"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "rdlmpc.launch.cli",
                "deploy",
                "--preset",
                "fast",
                "--agents",
                str(args.agents),
                "--out",
                str(deploy),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        precompile(cfg, DiskProblemCache(cache_dir()))  # as `rdlmpc run` does: the agents only load the problems
        env = {**os.environ, **node_env()}
        with network_namespaces(tag, 2, net) as (address, names):
            # netns, loopback, loopback, netns, ...: a load that drifts during the invocation favours neither
            layouts = [lay for k in range(args.repeat) for lay in (("netns", "loopback"), ("loopback", "netns"))[k % 2]]
            for i, layout in enumerate(layouts):
                row = one_run(layout, args.agents, work, deploy, conf, address, names, env, i)
                rows.append((layout, row))
                print(
                    f"  run {i} {layout:8s}: {row['ticks']} ticks, latency median {row['lat_med']:.1f} ms, "
                    f"CPU/tick host 0 {row['host 0']:.1f} A {row['host A']:.1f} B {row['host B']:.1f} ms "
                    f"(window {row['window_s']:.2f} s), load {os.getloadavg()[0]:.1f}",
                    flush=True,
                )
    # network_namespaces raised if anything it made were left; say so when nothing was.
    print("cleanup: the bridge, veths and namespaces are removed (checked)")
    load1 = os.getloadavg()

    print(
        f"\nfast preset, lockstep, N = {args.agents} ({args.agents // 2} per host A/B), {args.duration:g} s "
        f"simulated, {args.repeat} runs per layout alternated; {os.cpu_count()} cores; "
        f"load average (1 min) {load0[0]:.1f} at start, {load1[0]:.1f} at end"
    )
    print("ms of CPU per tick; host 0 = router + plant + recorder (router also apart); median over runs")
    cols = ("lat_med", "lat_p99", "host 0", "router", "host A", "host B", "agent", "all")
    heads = ("lat med", "lat p99", "host 0", "router", "host A", "host B", "/agent", "all")
    print_medians(rows, ("netns", "loopback"), cols, heads, ("missing", "misses", "lost"))
    return 0


def print_medians(rows: list[tuple[str, dict]], layouts: tuple[str, ...], cols, heads, counts: tuple[str, ...]) -> None:
    """One line per layout: the median over its runs of each of ``cols`` (headed ``heads``), the sum of ``counts``."""
    print(f"{'layout':>9s} " + " ".join(f"{h:>8s}" for h in (*heads, *counts)))
    for layout in layouts:
        mine = [r for lay, r in rows if lay == layout]
        med = " ".join(f"{float(np.median([r[c] for r in mine])):8.2f}" for c in cols)
        print(f"{layout:>9s} {med} " + " ".join(f"{sum(int(r[c]) for r in mine):8d}" for c in counts))


if __name__ == "__main__":
    sys.exit(main())
